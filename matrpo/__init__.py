"""The application around the processes: the launcher (matrpo-run), experiments, the GIF
renderer, plots and the access CLI. No library package imports it."""
