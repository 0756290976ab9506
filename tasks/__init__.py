"""Pure functions on numpy arrays: no dask, no files, no storage imports."""
