"""Fuzzing every reader: mutated valid files (truncation, bit flips, overwritten byte runs) must end in success or
Mango's own one-line error, never another exception. CI runs a short budget (``MANGO_FUZZ_EXAMPLES``, default 12
per reader); set it higher for long runs."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import mango_data
from mango_data.errors import MangoError
from tests import helpers

EXAMPLES = int(os.environ.get("MANGO_FUZZ_EXAMPLES", "12"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])  # fmt: skip


@st.composite
def mutations(draw):
    """A list of edits to apply to a file's bytes: ('cut', fraction) | ('flip', fraction, bit) | ('run', fraction,
    length, byte)."""
    kind = draw(st.sampled_from(["cut", "flip", "run", "flips"]))
    if kind == "cut":
        return [("cut", draw(st.floats(0.0, 0.999)))]
    if kind == "flips":
        return [("flip", draw(st.floats(0.0, 0.999)), draw(st.integers(0, 7))) for _ in range(draw(st.integers(2, 8)))]
    if kind == "flip":
        return [("flip", draw(st.floats(0.0, 0.999)), draw(st.integers(0, 7)))]
    return [("run", draw(st.floats(0.0, 0.999)), draw(st.integers(1, 64)), draw(st.integers(0, 255)))]


def mutate(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for edit in edits:
        at = int(edit[1] * len(b)) if b else 0
        if edit[0] == "cut":
            b = b[:at]
        elif edit[0] == "flip" and b:
            b[at] ^= 1 << edit[2]
        elif edit[0] == "run" and b:
            b[at : at + edit[2]] = bytes([edit[3]]) * len(b[at : at + edit[2]])
    return bytes(b)


def clean_or_mango_error(fn, *args):
    try:
        fn(*args)
    except MangoError as exc:
        assert "\n" not in str(exc)


def make_originals(root: Path) -> dict:
    """A valid file of every format read, in ``root``."""
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.curation.export import export_mcap

    npz = helpers.uneven_episodes(root / "antmaze-medium-navigate-v0.npz", [20, 30, 25])
    h5 = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [4, 6])
    zarrs = helpers.robofactory_zarr(root / "zarr", [4, 5])
    ds = root / "ds"
    convert(npz, ds, ConvertOptions("2x4"))
    mcap = root / "ds.mcap"
    export_mcap(mango_data.open(str(ds)), mcap)
    return {"npz": npz, "h5": h5, "zarr": zarrs, "ds": ds, "mcap": mcap}


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    return make_originals(tmp_path_factory.mktemp("fuzz-originals"))


# ---- the targets: a valid file mutated by ``edits`` (in ``work``), read; shared with atheris_readers.py ----


def fuzz_npz(originals: dict, work: Path, edits: list, part: str | None = None) -> None:
    from mango_data.sources import load_source

    path = work / "antmaze-medium-navigate-v0.npz"
    path.write_bytes(mutate(originals["npz"].read_bytes(), edits))
    clean_or_mango_error(load_source, path)


def fuzz_h5(originals: dict, work: Path, edits: list, part: str | None = None) -> None:
    from mango_data.convert.entities import EntityOptions, convert_entities

    path = work / "LiftBarrier-rf.h5"
    path.write_bytes(mutate(originals["h5"].read_bytes(), edits))
    shutil.copyfile(originals["h5"].with_suffix(".json"), path.with_suffix(".json"))
    out = work / "out"
    shutil.rmtree(out, ignore_errors=True)
    clean_or_mango_error(convert_entities, [str(path)], out, EntityOptions(image_size=8, workers=1))
    assert out.exists() == (out / "manifest.json").exists()  # nothing half-written


def fuzz_zarr(originals: dict, work: Path, edits: list, part: str | None = None) -> None:
    from mango_data.convert.entities import EntityOptions, convert_entities

    copies = []
    for p in originals["zarr"]:
        dest = work / p.name
        shutil.rmtree(dest, ignore_errors=True)
        shutil.copytree(p, dest)
        copies.append(dest)
    target = copies[0] / (part or PARTS["zarr"][0])
    if target.exists():
        target.write_bytes(mutate(target.read_bytes(), edits))
    out = work / "out"
    shutil.rmtree(out, ignore_errors=True)
    clean_or_mango_error(convert_entities, [str(c) for c in copies], out, EntityOptions(image_size=8, workers=1))
    assert out.exists() == (out / "manifest.json").exists()


def fuzz_mcap(originals: dict, work: Path, edits: list, part: str | None = None) -> None:
    from mango_data.sources.mango_mcap import read_mango_mcap

    path = work / "ds.mcap"
    path.write_bytes(mutate(originals["mcap"].read_bytes(), edits))
    clean_or_mango_error(read_mango_mcap, path)


def fuzz_dataset(originals: dict, work: Path, edits: list, part: str | None = None) -> None:
    ds = work / "ds"
    shutil.rmtree(ds, ignore_errors=True)
    shutil.copytree(originals["ds"], ds)
    part = part or PARTS["dataset"][0]
    if part == "manifest":
        target = ds / "manifest.json"
    elif part == "zarr.json":
        target = ds / "shards" / "shard-00000.zarr" / "data" / "state" / "zarr.json"
    else:
        target = next(p for p in sorted((ds / "shards" / "shard-00000.zarr" / "data" / "state" / "c").rglob("*"))
                      if p.is_file())  # fmt: skip
    target.write_bytes(mutate(target.read_bytes(), edits))

    def read_everything(path: str) -> None:
        d = mango_data.open(path)
        for name in d.array_names:
            d.array(name)
        for deep in (False, True):
            report = mango_data.validate(path, deep=deep)
            assert all("\n" not in p for p in report.problems)

    clean_or_mango_error(read_everything, str(ds))


TARGETS = {"npz": fuzz_npz, "h5": fuzz_h5, "zarr": fuzz_zarr, "mcap": fuzz_mcap, "dataset": fuzz_dataset}
PARTS = {  # the file of a directory format that a case mutates
    "zarr": ["data/state/0.0", "data/head_camera/0.0.0.0", "meta/episode_ends/.zarray", "data/action/.zarray",
             ".zgroup"],
    "dataset": ["manifest", "chunk", "zarr.json"],
}  # fmt: skip


@FUZZ
@given(edits=mutations())
def test_ogbench_npz(originals, tmp_path, edits):
    fuzz_npz(originals, tmp_path, edits)


@FUZZ
@given(edits=mutations())
def test_maniskill_h5(originals, tmp_path, edits):
    fuzz_h5(originals, tmp_path, edits)


@FUZZ
@given(edits=mutations(), which=st.sampled_from(PARTS["zarr"]))
def test_robofactory_zarr(originals, tmp_path, edits, which):
    fuzz_zarr(originals, tmp_path, edits, which)


@FUZZ
@given(edits=mutations())
def test_mango_mcap(originals, tmp_path, edits):
    fuzz_mcap(originals, tmp_path, edits)


@FUZZ
@given(edits=mutations(), part=st.sampled_from(PARTS["dataset"]))
def test_mango_dataset(originals, tmp_path, edits, part):
    fuzz_dataset(originals, tmp_path, edits, part)


def test_atheris_entry_point():
    """``atheris_readers.py`` runs a target under atheris; without atheris (not a CI dependency) it says so in one
    line and exits 2."""
    import importlib.util
    import subprocess
    import sys

    script = Path(__file__).with_name("atheris_readers.py")
    r = subprocess.run([sys.executable, str(script), "npz", "-runs=3"], capture_output=True, text=True, timeout=300)
    if importlib.util.find_spec("atheris") is None:
        assert r.returncode == 2 and r.stderr.splitlines() == [
            "atheris is not installed (pip install atheris); it is only needed for long fuzz runs"]  # fmt: skip
    else:
        assert r.returncode == 0, r.stderr
    r = subprocess.run([sys.executable, str(script), "jpeg"], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.startswith("usage: ") and len(r.stderr.splitlines()) == 1


def test_mutations_do_change_files(originals):
    data = originals["npz"].read_bytes()
    assert mutate(data, [("cut", 0.5)]) == data[: len(data) // 2]
    assert mutate(data, [("flip", 0.0, 0)])[0] == data[0] ^ 1
    assert np.frombuffer(mutate(data, [("run", 0.0, 4, 7)])[:4], np.uint8).tolist() == [7] * 4
    assert json.loads(originals["ds"].joinpath("manifest.json").read_text())["format"] == "mango-shards"
    assert Path(originals["mcap"]).stat().st_size > 0


# ---- cases the atheris runs found ----


def test_column_indices_past_any_array(originals, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(originals["ds"], ds)
    path = ds / "manifest.json"
    m = json.loads(path.read_text())
    m["agents"][0]["obs_columns"][-1] = 10**60
    path.write_text(json.dumps(m))
    with pytest.raises(MangoError, match=r"malformed manifest: agents\[0\]\.obs_columns is not a list of column"):
        mango_data.open(str(ds))
    m["agents"][0]["obs_columns"][-1] = 29
    path.write_text(json.dumps(m))
    for deep in (False, True):
        problems = mango_data.validate(str(ds), deep=deep).problems
        assert problems and all("\n" not in p for p in problems)
    assert any("columns go past data/state's 29" in p for p in mango_data.validate(str(ds)).problems)


def test_a_mango_export_with_a_damaged_manifest(originals, monkeypatch):
    from mango_data.sources import mango_mcap as mcap

    monkeypatch.setattr(mcap, "mango_metadata", lambda path: {"manifest": {"agents": []}, "rows": "3"})
    with pytest.raises(MangoError, match=r"the embedded Mango manifest lacks agents, params or arrays"):
        mcap.read_mango_mcap(originals["mcap"])
