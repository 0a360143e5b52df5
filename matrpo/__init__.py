"""The application around the processes: run configuration, launcher, plots."""
