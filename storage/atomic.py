"""Atomic creation of directory trees (zarr stores, per-dataset result folders).

A directory is built under a hidden temporary sibling name and renamed to its
final name only when the ``with`` block finishes without an exception, so a
reader never sees a half-written tree under the final name.  Temporary names
are ``.NAME.tmp-<hex>``; a replaced target is first moved to
``.NAME.old-<hex>`` and deleted only after the new tree is in place.

Ownership: every temporary carries a marker file (:data:`MARKER`) from its creation until it is
renamed into place (the marker is removed first), and a replaced tree gets the marker as soon as
it has been moved aside.  :func:`is_our_temporary` accepts only a name of that pattern which is a
real directory holding the marker, so cleaning up never deletes a user's folder that merely looks
like one of ours.  ``may_replace`` lets a caller say which existing trees it may replace.
"""

from __future__ import annotations

import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = ["MARKER", "atomic_directory", "is_temporary_name", "is_our_temporary", "mark_temporary"]

_TEMP_RE = re.compile(r"\..+\.(tmp|old)-[0-9a-f]{32}")
# present inside a temporary (or a moved-aside old tree) only while it is ours to delete
MARKER = ".ctc-cad-partial"


def is_temporary_name(name: str | os.PathLike | Any) -> bool:
    """True if ``name`` (a path, a storage.location.RemotePath, or its last component) is one of our
    temporaries."""
    base = Path(name).name if isinstance(name, (str, os.PathLike)) else str(name.name)
    return bool(_TEMP_RE.fullmatch(base))


def is_our_temporary(path: str | os.PathLike) -> bool:
    """True if ``path`` is a temporary directory made by :func:`atomic_directory` (name and marker)."""
    path = Path(path)
    return (
        is_temporary_name(path)
        and path.is_dir()
        and not path.is_symlink()
        and (path / MARKER).is_file()
        and not (path / MARKER).is_symlink()
    )


def mark_temporary(path: str | os.PathLike) -> None:
    """(Re)write the marker in a temporary directory (e.g. after a writer emptied it)."""
    _mark(Path(path))


def _mark(path: Path) -> None:
    with open(path / MARKER, "w") as f:
        f.write("ctc-cad temporary: safe to delete when no ctc-cad process is running\n")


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
def atomic_directory(
    path: str | os.PathLike,
    *,
    overwrite: bool = False,
    may_replace: Callable[[Path], bool] | None = None,
) -> Iterator[Path]:
    """Build a directory under a temporary sibling name; rename it into place on success.

    Parameters
    ----------
    path : str or path-like
        Final location of the directory. Its parent must exist.
    overwrite : bool, keyword-only
        Replace an existing ``path``. The old tree is removed only after the new
        one has been renamed into place; until then it stays intact.
    may_replace : callable, optional, keyword-only
        With ``overwrite``: called with an existing ``path`` (on entry and again at commit
        time); if it returns False the tree is not ours to replace and FileExistsError is
        raised, leaving it untouched. Default: any existing tree may be replaced.

    Yields
    ------
    tmp : pathlib.Path
        The (already created, empty) temporary directory to fill.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``overwrite`` is false (checked on entry and again
        at commit time), or ``may_replace`` refuses it.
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
    _check_replace(path, overwrite=overwrite, may_replace=may_replace)

    tmp = parent / f".{path.name}.tmp-{uuid.uuid4().hex}"
    tmp.mkdir()
    try:
        _mark(tmp)
        yield tmp
        _commit(tmp, path, overwrite=overwrite, may_replace=may_replace)
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(parent)


def _check_replace(path: Path, *, overwrite: bool, may_replace: Callable[[Path], bool] | None) -> None:
    if not (path.exists() or path.is_symlink()):
        return
    if not overwrite:
        raise FileExistsError(f"{path} already exists (pass --overwrite / overwrite=True to replace it)")
    if may_replace is not None and (path.is_symlink() or not may_replace(path)):
        raise FileExistsError(f"{path} already exists and was not made by ctc-cad; refusing to replace it")


def _commit(tmp: Path, path: Path, *, overwrite: bool, may_replace: Callable[[Path], bool] | None) -> None:
    # the marker goes first: once renamed, the tree is a result, never a leftover to clean up
    (tmp / MARKER).unlink(missing_ok=True)
    if not (path.exists() or path.is_symlink()):
        os.rename(tmp, path)
        return
    _check_replace(path, overwrite=overwrite, may_replace=may_replace)
    old = path.parent / f".{path.name}.old-{uuid.uuid4().hex}"
    os.rename(path, old)
    if old.is_dir() and not old.is_symlink():
        try:
            _mark(old)  # ours now: a crash before its removal leaves a cleanable leftover
        except OSError:
            pass
    try:
        os.rename(tmp, path)
    except BaseException:
        os.rename(old, path)  # put the previous tree back, no longer marked for deletion
        (path / MARKER).unlink(missing_ok=True)
        raise
    _remove(old)
