"""The only code that touches zarr, files and metadata."""
