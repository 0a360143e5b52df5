"""The run contract: what every process of a run loads, and nothing above it."""
