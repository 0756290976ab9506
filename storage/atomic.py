"""Atomic creation of directory trees (zarr stores, per-dataset result folders).

A directory is built under a hidden temporary sibling name and renamed to its
final name only when the ``with`` block finishes without an exception, so a
reader never sees a half-written tree under the final name.  Temporary names
are ``.NAME.tmp-<hex>``; a replaced target is first moved to
``.NAME.old-<hex>`` and deleted only after the new tree is in place.
"""

from __future__ import annotations

import os
import re
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_directory", "is_temporary_name"]

_TEMP_RE = re.compile(r"^\..+\.(tmp|old)-[0-9a-f]{32}$")


def is_temporary_name(name: str | os.PathLike) -> bool:
    """True if ``name`` (a path or its last component) is one of our temporaries."""
    return bool(_TEMP_RE.match(Path(name).name))


def _fsync_dir(path: Path) -> None:
    # Makes the rename durable; some file systems refuse fsync on a directory.
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


@contextmanager
def atomic_directory(path: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory under a temporary sibling name; rename it into place on success.

    Parameters
    ----------
    path : str or path-like
        Final location of the directory. Its parent must exist.
    overwrite : bool, keyword-only
        Replace an existing ``path``. The old tree is removed only after the new
        one has been renamed into place; until then it stays intact.

    Yields
    ------
    tmp : pathlib.Path
        The (already created, empty) temporary directory to fill.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``overwrite`` is false (checked on entry and again
        at commit time).
    FileNotFoundError
        The parent directory does not exist.

    Notes
    -----
    On an exception inside the block the temporary directory is removed and
    the exception propagates; ``path`` is untouched.
    """
    path = Path(path)
    if path.name in ("", ".", ".."):
        raise ValueError(f"invalid output path {str(path)!r}")
    parent = path.parent
    if not parent.is_dir():
        raise FileNotFoundError(f"parent directory of {path} does not exist")
    if (path.exists() or path.is_symlink()) and not overwrite:
        raise FileExistsError(f"{path} already exists (pass --overwrite / overwrite=True to replace it)")

    tmp = parent / f".{path.name}.tmp-{uuid.uuid4().hex}"
    tmp.mkdir()
    try:
        yield tmp
        _commit(tmp, path, overwrite=overwrite)
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(parent)


def _commit(tmp: Path, path: Path, *, overwrite: bool) -> None:
    if not (path.exists() or path.is_symlink()):
        os.rename(tmp, path)
        return
    if not overwrite:
        raise FileExistsError(f"{path} already exists (pass --overwrite / overwrite=True to replace it)")
    old = path.parent / f".{path.name}.old-{uuid.uuid4().hex}"
    os.rename(path, old)
    try:
        os.rename(tmp, path)
    except BaseException:
        os.rename(old, path)  # put the previous tree back
        raise
    _remove(old)
