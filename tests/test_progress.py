"""``synth`` and ``ingest`` print one progress line per dataset to stderr; ``-q`` silences them."""

import re
import time

import numpy as np

from ctc_cad.workflows.cli import main

LINE = re.compile(r"^(synth|ingest) (\d+)/(\d+) (\S+\.zarr) (\d+\.\d) s$")


def _lines(err):
    return [m.groups() for m in map(LINE.match, err.splitlines()) if m]


def test_synth_prints_one_line_per_dataset(tmp_path, capsys):
    t0 = time.perf_counter()
    assert main(["synth", str(tmp_path / "c"), "--patients", "2", "--seed", "3"]) == 0
    wall = time.perf_counter() - t0
    out, err = capsys.readouterr()
    lines = _lines(err)
    assert len(lines) == 4 and len(err.splitlines()) == 4  # nothing else on stderr
    # counted as they finish (two threads: any order of stores, but 1/4 .. 4/4)
    assert [int(done) for _, done, _, _, _ in lines] == [1, 2, 3, 4]
    assert {total for _, _, total, _, _ in lines} == {"4"}
    written = sorted(p.name for p in (tmp_path / "c").iterdir())
    assert (
        sorted(name for _, _, _, name, _ in lines)
        == written
        == [
            "P001_prone.zarr",
            "P001_supine.zarr",
            "P002_prone.zarr",
            "P002_supine.zarr",
        ]
    )
    # each line's time is that dataset's, within the command's wall time
    assert all(0.0 <= float(sec) <= wall + 0.05 for *_, sec in lines)
    assert "4 datasets in" in out  # the closing line stays on stdout


def test_synth_quiet_prints_no_progress(tmp_path, capsys):
    assert main(["-q", "synth", str(tmp_path / "c"), "--patients", "1"]) == 0
    assert capsys.readouterr().err == ""
    assert main(["synth", str(tmp_path / "d"), "--patients", "1", "-q"]) == 0  # after the subcommand too
    assert capsys.readouterr().err == ""


def test_ingest_prints_one_line(tmp_path, capsys):
    np.save(tmp_path / "vol.npy", np.full((8, 16, 16), -1000, dtype=np.int16))
    store = tmp_path / "case01.zarr"
    assert main(["ingest", str(tmp_path / "vol.npy"), str(store), "--spacing", "1", "1", "1"]) == 0
    out, err = capsys.readouterr()
    assert _lines(err) == [("ingest", "1", "1", "case01.zarr", _lines(err)[0][4])]
    assert out.strip().endswith("case01.zarr")
    np.save(tmp_path / "vol2.npy", np.full((8, 16, 16), -1000, dtype=np.int16))
    assert (
        main(
            [
                "ingest",
                "-q",
                str(tmp_path / "vol2.npy"),
                str(tmp_path / "c2.zarr"),
                "--spacing",
                "1",
                "1",
                "1",
            ]
        )
        == 0
    )
    assert _lines(capsys.readouterr().err) == []


def test_failed_ingest_prints_no_progress(tmp_path, capsys):
    np.save(tmp_path / "vol.npy", np.zeros((8, 16, 16), dtype=np.int16))
    # no spacing for a .npy: an error, and no line claiming a dataset was written
    assert main(["ingest", str(tmp_path / "vol.npy"), str(tmp_path / "x.zarr")]) == 2
    err = capsys.readouterr().err
    assert _lines(err) == [] and err.startswith("ctc-cad: error:")
    assert not (tmp_path / "x.zarr").exists()
