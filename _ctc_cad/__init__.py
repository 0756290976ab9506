"""ctc-cad: colonic polyp candidates in CT colonography by surface curvature, as a Dask dataflow.

The code lives in three subpackages: :mod:`ctc_cad.tasks` (pure functions on numpy arrays),
:mod:`ctc_cad.storage` (stores, files and metadata) and :mod:`ctc_cad.workflows` (Dask graphs,
schedulers and the command line).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    # one place for the version: the distribution's metadata (pyproject.toml)
    __version__: str = version("ctc-cad")
except PackageNotFoundError:  # pragma: no cover - running from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
