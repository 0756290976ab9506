"""One rule for every path ctc-cad writes or deletes (docs/robustness.md, "Hostile and damaged inputs").

* A dataset id, wherever it comes from (``ingest --id``, a store's ``ctc_cad.dataset_id``, a store's
  folder name), is accepted only by :func:`check_dataset_id`: 1-128 characters of letters, digits,
  ``.``, ``_`` or ``-``, starting with a letter or digit, so never ``.``, ``..``, a path, a hidden or
  temporary name, or anything with a newline.
* Every path built from such an id is resolved and checked by :func:`inside` to lie strictly inside
  the folder it belongs to before anything is created, replaced or removed (symbolic links are
  followed, so a link pointing out of ``--out`` is refused too).
* A results folder never overlaps an input store (:func:`overlaps`).
* The same rules hold for fsspec URLs (storage/location.py): there a path is normalised (``..``
  refused), there are no links, and a URL is inside another only under the same scheme and
  prefix; a URL and a local path never overlap.
"""

from __future__ import annotations

import re
from pathlib import Path

from .location import RemotePath, Where, location

__all__ = [
    "DATASET_ID_PATTERN",
    "RESERVED_RESULT_NAMES",
    "UnsafePathError",
    "check_dataset_id",
    "check_reserved_names",
    "inside",
    "is_within",
    "overlaps",
]

# fullmatch, not match: "$" would accept a trailing newline
DATASET_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")

# Names the cohort run writes at the top of --out (workflows/cohort.py, workflows/report.py): a dataset
# with one of these ids would overwrite, or be overwritten by, the run's own files. Compared
# case-insensitively (case-insensitive file systems).
RESERVED_RESULT_NAMES = frozenset(
    {
        "summary.json",
        "report.html",
        "datasets",  # one report page per dataset
        "snapshots",
        "fig8_fp_vs_n.png",
        "sensitivity_by_size.csv",
        "timing.csv",
    }
)


class UnsafePathError(ValueError):
    """A path would leave the folder it must stay in, or would overwrite something not ours."""


def check_dataset_id(value: object, *, what: str = "dataset id") -> str:
    """Return ``value`` if it is a safe dataset id, else raise a one-line ValueError.

    Parameters
    ----------
    value : object
        Candidate id (from ``--id``, a store's metadata or a store's folder name).
    what : str, keyword-only
        How the error message names the value (e.g. ``"dataset id in store metadata"``).

    Returns
    -------
    dataset_id : str
        ``value`` unchanged.

    Raises
    ------
    ValueError
        Not a string, or not 1-128 characters of letters, digits, ``.``, ``_``, ``-`` starting
        with a letter or digit (this excludes ``.``, ``..``, ``/``, absolute paths, hidden and
        temporary names, whitespace and control characters).

    Examples
    --------
    >>> check_dataset_id("P001_supine")
    'P001_supine'
    >>> check_dataset_id("../victim")
    Traceback (most recent call last):
    ...
    ValueError: dataset id '../victim' must be 1-128 characters of letters, digits, '.', '_' or '-', starting with a letter or digit
    """
    if not isinstance(value, str) or not DATASET_ID_PATTERN.fullmatch(value):
        shown = repr(value) if len(repr(value)) <= 80 else repr(value)[:77] + "..."
        raise ValueError(
            f"{what} {shown} must be 1-128 characters of letters, digits, '.', '_' or '-', "
            "starting with a letter or digit"
        )
    return value


def inside(root: Where, path: Where, *, what: str = "path") -> Path | RemotePath:
    """``path`` resolved, after checking it lies strictly inside ``root`` (also resolved).

    Parameters
    ----------
    root : str or path-like
        The folder ``path`` must stay in (e.g. ``--out``).
    path : str or path-like
        Absolute, or relative to the current directory.
    what : str, keyword-only
        How the error message names ``path``.

    Returns
    -------
    resolved : pathlib.Path

    Raises
    ------
    UnsafePathError
        ``path`` resolves to ``root`` itself or to anything outside it (``..``, an absolute path,
        a symbolic link pointing elsewhere).
    """
    root_l, path_l = location(root), location(path)
    if isinstance(root_l, RemotePath) or isinstance(path_l, RemotePath):
        if not (
            isinstance(root_l, RemotePath)
            and isinstance(path_l, RemotePath)
            and path_l != root_l
            and path_l.is_relative_to(root_l)
        ):
            raise UnsafePathError(
                f"{what} {str(path)!r} is not inside {str(root)!r}; refusing to write there"
            )
        return path_l
    root_r = root_l.resolve()
    path_r = path_l.resolve()
    if path_r == root_r or not path_r.is_relative_to(root_r):
        raise UnsafePathError(f"{what} {str(path)!r} is not inside {str(root)!r}; refusing to write there")
    return path_r


def is_within(path: Where, root: Where) -> bool:
    """True if ``path`` (resolved) is ``root`` or lies inside it; a URL and a local path: False."""
    p, r = location(path), location(root)
    if isinstance(p, RemotePath) or isinstance(r, RemotePath):
        return isinstance(p, RemotePath) and p.is_relative_to(r)
    rp, rr = p.resolve(), r.resolve()
    return rp == rr or rp.is_relative_to(rr)


def overlaps(a: Where, b: Where) -> bool:
    """True if ``a`` and ``b`` (resolved) are the same, or one lies inside the other."""
    return is_within(a, b) or is_within(b, a)


def check_reserved_names(out: Where) -> None:
    """Refuse a results folder holding a user's item where a cohort file goes.

    ``summary.json``, ``report.html`` and the other :data:`RESERVED_RESULT_NAMES` are rewritten
    on every run; a folder or link in place of one of those files (or a file or link in place
    of the ``datasets``/``snapshots`` folders) is refused, never replaced.

    Raises
    ------
    UnsafePathError
        Naming the item.
    """
    root = location(out)
    for name in sorted(RESERVED_RESULT_NAMES):
        path = root / name
        folder = "." not in name  # datasets/, snapshots/ are folders; the rest are files
        if path.is_symlink() or (path.exists() and path.is_dir() != folder):
            kind = "a link" if path.is_symlink() else ("a file" if folder else "a folder")
            raise UnsafePathError(
                f"--out {out} holds {kind} named {name!r} that ctc-cad would replace; move it away"
            )
