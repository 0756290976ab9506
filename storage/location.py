"""Where stores and results live: a local path, a ``file://`` URL, or an fsspec URL (``s3://`` ...).

:func:`location` turns what the user gave into a :class:`pathlib.Path` (plain paths and ``file://``
URLs: every local rule, atomic renames and ``flock`` included, stays as it is) or a
:class:`RemotePath`, a small path-like object over an fsspec file system offering the part of the
:class:`pathlib.Path` interface the storage code uses (``/``, ``name``, ``parent``, ``exists``,
``is_dir``, ``is_file``, ``open``, ``iterdir``, ``rglob("*")``, ...). Code written against that
subset reads and writes both.

Credentials never travel in a URL: a URL with a user or password part is refused (they would end up
in logs, summary.json and task keys). fsspec finds them the usual way: the environment
(``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL``, ...), the provider's own
config files, or fsspec's config (``FSSPEC_S3_ENDPOINT_URL=...`` or a JSON file in
``FSSPEC_CONFIG_DIR``). ``str(RemotePath)`` is the bare URL, so a Dask worker given it rebuilds
the file system from its own environment. docs/storage.md has the deployment side.
"""

from __future__ import annotations

import os
import posixpath
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from types import SimpleNamespace
from typing import Any, TypeAlias
from urllib.parse import unquote, urlsplit

__all__ = [
    "RemotePath",
    "RemoteStorageError",
    "remote_errors",
    "location",
    "is_url",
    "relpath",
    "zarr_store",
    "OBJECT_STORE_PROTOCOLS",
    "Where",
]

_SCHEME = re.compile(r"([A-Za-z][A-Za-z0-9+.-]*)://")
_FOLDED = re.compile(r"[A-Za-z][A-Za-z0-9+.-]+:")  # what pathlib leaves of "s3://": a part "s3:"
# file systems with no real folders (a "folder" is a key prefix) and no rename
OBJECT_STORE_PROTOCOLS = frozenset({"s3", "s3a", "gs", "gcs", "az", "abfs", "abfss", "adl", "oss", "r2"})


def is_url(target: object) -> bool:
    """True if ``target`` names a non-local location (an fsspec URL other than ``file://``)."""
    if isinstance(target, RemotePath):
        return True
    if not isinstance(target, str):
        return False
    m = _SCHEME.match(target)
    return m is not None and m.group(1).lower() != "file"


def location(target: Any) -> Path | RemotePath:
    """The local :class:`~pathlib.Path` or :class:`RemotePath` that ``target`` names.

    Parameters
    ----------
    target : str, path-like or RemotePath
        A plain path, a ``file:///abs/path`` URL, or an fsspec URL (``s3://bucket/prefix``).

    Returns
    -------
    Path or RemotePath

    Raises
    ------
    ValueError
        A URL carrying credentials, a query or fragment, a ``..`` component, a relative
        ``file://`` URL, a chained URL (``a::b://``), or a protocol fsspec cannot load (its
        package missing).
    """
    if isinstance(target, RemotePath):
        return target
    m = _SCHEME.match(target) if isinstance(target, str) else None
    if not m:
        if isinstance(target, str) and ("://" in target or "::" in target.split("/", 1)[0]):
            raise ValueError(f"{target!r} is not a supported URL (scheme://bucket/path, no chaining)")
        path = Path(target)
        if path.parts and _FOLDED.fullmatch(path.parts[0]):
            # Path("s3://b/x") is the local path s3:/b/x: writing there would be a silent mistake
            raise ValueError(f"{path} looks like a URL folded by pathlib; pass the URL as a string")
        return path
    scheme = m.group(1).lower()
    parts = urlsplit(target)
    if parts.query or parts.fragment:
        raise ValueError(f"{scheme}:// URL with a query or fragment is not supported")
    if "@" in parts.netloc:
        # never echo it: the part before '@' is a secret
        raise ValueError(
            f"a {scheme}:// URL must not carry credentials; give them through the environment or fsspec config"
        )
    if scheme == "file":
        if parts.netloc not in ("", "localhost"):
            raise ValueError(f"file:// URL must be absolute (file:///path), got host {parts.netloc!r}")
        return Path(unquote(parts.path))
    return RemotePath.from_url(target)


class RemotePath:
    """A file or folder on an fsspec file system, with the :class:`pathlib.Path` methods storage uses.

    Object stores have no folders: a folder is the set of keys under a prefix, it "exists" once
    something is stored under it, :meth:`mkdir` does nothing there, and nothing can be renamed.
    Symbolic links do not exist (:meth:`is_symlink` is False).

    Parameters
    ----------
    fs : fsspec.AbstractFileSystem
    path : str
        The path as the file system names it (``bucket/prefix/key`` for s3), no protocol.
    scheme : str
        The URL scheme (``s3``), used by :meth:`__str__`.
    """

    __slots__ = ("fs", "path", "scheme", "_kind")

    def __init__(self, fs, path: str, scheme: str, *, _kind: str | None = None) -> None:
        if ".." in path.split("/"):  # a key is never resolved upwards: s3://b/../c would be bucket c
            raise ValueError(f"{scheme}:// path with a '..' component is refused")
        path = path.strip("/")
        path = posixpath.normpath(path) if path else ""
        if path == ".":
            path = ""
        self.fs = fs
        self.path = path
        self.scheme = scheme
        self._kind = _kind  # "file" or "directory" when just listed, else None (ask the store)

    @classmethod
    def from_url(cls, url: str) -> RemotePath:
        """Parse ``scheme://path`` and get its file system (fsspec config and environment apply)."""
        import fsspec

        scheme = url.split("://", 1)[0].lower()
        try:
            fs, path = fsspec.core.url_to_fs(url)
        except ImportError as exc:
            extra = " (pip install 'ctc-cad[s3]')" if scheme in ("s3", "s3a") else ""
            raise ValueError(
                f"{scheme}:// needs a package that is not installed{extra}: {exc.name}"
            ) from None
        except ValueError as exc:
            raise ValueError(f"{scheme}:// is not a protocol fsspec knows ({str(exc)[:80]})") from None
        return cls(fs, path, scheme)

    # ---- pure path operations
    def __str__(self) -> str:
        return f"{self.scheme}://{self.path}"

    def __repr__(self) -> str:
        return f"RemotePath({str(self)!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RemotePath) and (self.scheme, self.path) == (other.scheme, other.path)

    def __hash__(self) -> int:
        return hash((self.scheme, self.path))

    def __lt__(self, other: RemotePath) -> bool:
        # component-wise, as pathlib sorts, so listings sort the same on disk and in a bucket
        return self.parts < other.parts

    def __truediv__(self, name: str | PurePosixPath) -> RemotePath:
        return RemotePath(self.fs, f"{self.path}/{name}", self.scheme)

    @property
    def parts(self) -> tuple[str, ...]:
        return tuple(self.path.split("/")) if self.path else ()

    @property
    def name(self) -> str:
        return self.path.rsplit("/", 1)[-1]

    @property
    def parent(self) -> RemotePath:
        return RemotePath(self.fs, self.path.rsplit("/", 1)[0] if "/" in self.path else "", self.scheme)

    def with_name(self, name: str) -> RemotePath:
        return self.parent / name

    def resolve(self) -> RemotePath:
        return self  # already normal; no links to follow

    absolute = resolve

    def as_posix(self) -> str:
        return str(self)

    def relative_to(self, other: RemotePath) -> PurePosixPath:
        if not self.is_relative_to(other):
            raise ValueError(f"{self} is not inside {other}")
        return PurePosixPath(self.path).relative_to(other.path) if other.path else PurePosixPath(self.path)

    def is_relative_to(self, other: object) -> bool:
        return (
            isinstance(other, RemotePath)
            and other.scheme == self.scheme
            and (not other.path or self.path == other.path or self.path.startswith(other.path + "/"))
        )

    @property
    def is_object_store(self) -> bool:
        return self.scheme in OBJECT_STORE_PROTOCOLS

    # ---- queries (listing caches are dropped first: another process or a zarr store may have written)
    def _fresh(self) -> None:
        try:
            self.fs.invalidate_cache()
        except Exception:  # noqa: BLE001 - a file system without a cache
            pass

    def exists(self) -> bool:
        self._fresh()
        return bool(self.fs.exists(self.path))

    def is_dir(self) -> bool:
        if self._kind is not None:
            return self._kind == "directory"
        self._fresh()
        return bool(self.fs.isdir(self.path))

    def is_file(self) -> bool:
        if self._kind is not None:
            return self._kind == "file"
        self._fresh()
        return bool(self.fs.isfile(self.path))

    def is_symlink(self) -> bool:
        return False

    def stat(self) -> SimpleNamespace:
        return SimpleNamespace(st_size=int(self.fs.size(self.path)))

    def iterdir(self) -> Iterator[RemotePath]:
        self._fresh()
        for info in self.fs.ls(self.path, detail=True):
            child = RemotePath(self.fs, info["name"], self.scheme, _kind=info.get("type"))
            if child.path != self.path:  # some stores list a folder's own marker
                yield child

    def rglob(self, pattern: str) -> Iterator[RemotePath]:
        """Every file below (``pattern`` must be ``"*"``; folders are not listed: a bucket has none)."""
        if pattern != "*":
            raise ValueError(f"RemotePath.rglob supports only '*', got {pattern!r}")
        self._fresh()
        if not self.fs.isdir(self.path):
            return
        for name, info in sorted(self.fs.find(self.path, detail=True).items()):
            if info.get("type", "file") == "file" and name.rstrip("/") != self.path:
                yield RemotePath(self.fs, name, self.scheme, _kind="file")

    def glob(self, pattern: str) -> Iterator[RemotePath]:
        self._fresh()
        for name in sorted(self.fs.glob(f"{self.path}/{pattern}")):
            yield RemotePath(self.fs, name, self.scheme)

    # ---- reading and writing (a write is one object put: readers see the old or the new object)
    def open(self, mode: str = "r", **kwargs):
        return self.fs.open(self.path, mode, **kwargs)

    def read_bytes(self) -> bytes:
        return bytes(self.fs.cat_file(self.path))

    def read_text(self, encoding: str = "utf-8") -> str:
        return self.read_bytes().decode(encoding)

    def write_bytes(self, data: bytes) -> None:
        self.fs.pipe_file(self.path, bytes(data))

    def write_text(self, text: str, encoding: str = "utf-8") -> None:
        self.write_bytes(text.encode(encoding))

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        if not self.is_object_store:  # an object store makes a "folder" by writing under it
            self.fs.makedirs(self.path, exist_ok=exist_ok)

    def unlink(self, missing_ok: bool = False) -> None:
        try:
            self.fs.rm_file(self.path)
        except FileNotFoundError:
            if not missing_ok:
                raise

    def rmtree(self) -> None:
        """Delete everything under this prefix (the caller has checked it is ours)."""
        if self.fs.exists(self.path):
            self.fs.rm(self.path, recursive=True)
        self._fresh()

    def put(self, local: str | Path) -> None:
        """Upload one local file to this key."""
        self.fs.put_file(str(local), self.path)


# what the storage functions accept: a local path (str or path-like), a URL string, a RemotePath
Where: TypeAlias = "str | os.PathLike[str] | RemotePath"


def relpath(path: Path | RemotePath, root: Path | RemotePath) -> str:
    """``path`` relative to ``root`` as a '/'-separated string (both local, or both remote)."""
    rel: Any = path.relative_to(root)  # type: ignore[arg-type]  # same kind by construction
    return str(rel.as_posix())


def zarr_store(target: Path | RemotePath, *, read_only: bool = True):
    """What ``zarr.open_group(store=...)`` takes for ``target``: a local path string, or a zarr v3
    :class:`zarr.storage.FsspecStore` for a remote one (its own async file system, same config)."""
    if isinstance(target, RemotePath):
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(str(target), read_only=read_only)
    return str(target)


class RemoteStorageError(ValueError):
    """A remote store could not be reached or answered with an error (one line, no credentials)."""


# exceptions from these packages are the storage back end's (unreachable endpoint, refused
# credentials, throttling): shown as one line instead of a traceback
_BACKEND_MODULES = ("botocore", "aiobotocore", "aiohttp", "s3fs", "fsspec", "gcsfs", "adlfs", "urllib3")


def _from_backend(exc: BaseException) -> bool:
    """True if ``exc`` or an exception it was raised from comes from a storage back end."""
    seen = 0
    while exc is not None and seen < 8:
        if (type(exc).__module__ or "").startswith(_BACKEND_MODULES):
            return True
        exc = exc.__cause__ or exc.__context__  # type: ignore[assignment]
        seen += 1
    return False


@contextmanager
def remote_errors(what: str = "remote storage") -> Iterator[None]:
    """Turn a storage back end's exception (or a connection error) into :class:`RemoteStorageError`.

    The message is the exception's first line, which names the endpoint and never the
    credentials (botocore and s3fs do not put them in messages)."""
    try:
        yield
    except PermissionError as exc:
        if not _from_backend(exc):
            raise  # a local file's: its own message names the path
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else "access denied"
        raise RemoteStorageError(
            f"cannot use {what}: access refused (keys, or their rights): {text}"[:400]
        ) from None
    except (FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError):
        raise
    except Exception as exc:
        module = type(exc).__module__ or ""
        if not (module.startswith(_BACKEND_MODULES) or isinstance(exc, (ConnectionError, TimeoutError))):
            raise
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise RemoteStorageError(f"cannot use {what}: {type(exc).__name__}: {text}"[:400]) from None
