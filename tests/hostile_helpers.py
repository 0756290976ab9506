"""Shared helpers of the hostile-input tests: tiny stores that run in a fraction of a second,
re-sealing a hand-edited store, snapshots of folders."""

from __future__ import annotations

import hashlib
import json
import shutil
import socket
from pathlib import Path

import numpy as np

from ctc_cad.storage.volume import _integrity_record, write_volume

SPACING = (1.0, 0.9, 0.9)
SHAPE = (40, 36, 36)
CHUNKS = (16, 36, 36)
METHODS = "kernel"


def sphere_store(path: Path, radius: float, dataset_id: str | None = None) -> Path:
    """An air sphere (lumen) in soft tissue: a closed wall of ~1500-2500 vertices."""
    z, y, x = np.mgrid[: SHAPE[0], : SHAPE[1], : SHAPE[2]]
    c = np.array(SHAPE) / 2
    hu = np.where((z - c[0]) ** 2 + (y - c[1]) ** 2 + (x - c[2]) ** 2 < radius**2, -1000, 40).astype(np.int16)
    attrs = {"dataset_id": dataset_id or path.name.removesuffix(".zarr"), "ground_truth": {"polyps": []}}
    return write_volume(path, hu, spacing=SPACING, chunks=CHUNKS, attrs=attrs)


def make_cohort(folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    return [sphere_store(folder / "S0.zarr", 9.0), sphere_store(folder / "S1.zarr", 11.0)]


def edit_attrs(store: Path, fn, *, reseal: bool = True) -> None:
    """Change a store's ``ctc_cad`` attributes in place; re-seal its integrity record (as a
    self-consistent hostile store would be), or leave it stale."""
    meta = json.loads((store / "zarr.json").read_text())
    ctc = meta["attributes"]["ctc_cad"]
    fn(ctc)
    if reseal and "integrity" in ctc:
        arrays = sorted(ctc["integrity"]["chunks"])
        ctc.pop("integrity")
        (store / "zarr.json").write_text(json.dumps(meta))
        ctc["integrity"] = _integrity_record(store, ctc, arrays)
    (store / "zarr.json").write_text(json.dumps(meta))


def reseal(store: Path) -> None:
    edit_attrs(store, lambda ctc: None, reseal=True)


def strip_integrity(store: Path) -> None:
    """Make the store look like one written before integrity records."""
    edit_attrs(store, lambda ctc: ctc.pop("integrity", None), reseal=False)


def chunk_files(store: Path, array: str = "0") -> list[Path]:
    return sorted(p for p in (store / array).rglob("*") if p.is_file() and p.name != "zarr.json")


def snapshot(folder: Path) -> dict:
    """Every entry under ``folder`` (links not followed) with a hash of file contents."""
    out = {}
    if not folder.exists():
        return out
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        if p.is_symlink():
            out[rel] = ("link", str(p.readlink()))
        elif p.is_file():
            out[rel] = ("file", hashlib.blake2b(p.read_bytes(), digest_size=8).hexdigest())
        else:
            out[rel] = ("dir",)
    return out


def copy_store(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def closed_port() -> int:
    """A port on 127.0.0.1 where nothing listens (bound, then closed again): free for a test
    server to take, or an address that refuses connections."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
