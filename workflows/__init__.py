"""Dask graphs built from tasks and storage; scheduler choice; the command line."""
