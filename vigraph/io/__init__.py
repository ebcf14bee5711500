"""Readers and writers: EuRoC/ASL and TUM-VI datasets, TUM trajectories, tracks.csv."""
