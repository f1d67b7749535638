"""``mango-data export --format dp-zarr``: RoboFactory's per-agent Diffusion Policy zarr files, read back by zarr 2 in
its own virtual environment (as Diffusion Policy's ``ReplayBuffer`` reads them) and by ``mango-data convert``."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

import mango_data
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.convert.joint import ConvertOptions
from mango_data.convert.joint import convert as convert_joint
from mango_data.curation.dp_export import export_dp_zarr
from mango_data.errors import MangoError
from mango_data.format.reader import open_dataset
from tests import helpers

# What Diffusion Policy's ReplayBuffer does with a zarr (copy_from_path / create_from_group, with its zarr 2): open
# the store read-only, take every array of meta/ and of data/ whole, and require every data array to have
# episode_ends[-1] rows. Printed as JSON: shapes, dtypes, hashes, chunking, compressor, chunks stored.
ZARR2_READER = r"""
import hashlib, json, sys
import numpy as np
import zarr

assert int(zarr.__version__.split(".")[0]) == 2, zarr.__version__
out = {"zarr": zarr.__version__, "stores": {}}
for path in sys.argv[1:]:
    root = zarr.open(path, "r")
    assert isinstance(root, zarr.hierarchy.Group), type(root)
    assert "data" in root and "meta" in root and "episode_ends" in root["meta"]
    meta = {key: (np.array(v) if len(v.shape) == 0 else v[:]) for key, v in root["meta"].items()}
    ends = meta["episode_ends"]
    data = {}
    for key in root["data"].keys():
        array = root["data"][key]
        values = array[:]
        assert values.shape[0] == ends[-1], (key, values.shape, ends[-1])
        data[key] = {"shape": list(values.shape), "dtype": str(values.dtype),
                     "sha256": hashlib.sha256(np.ascontiguousarray(values).data).hexdigest(),
                     "chunks": list(array.chunks), "compressor": array.compressor.get_config(),
                     "filters": array.filters, "stored": array.nchunks_initialized, "nchunks": array.nchunks}
    out["stores"][path] = {"episode_ends": ends.tolist(), "episode_ends_dtype": str(ends.dtype),
                           "zarr_format": json.loads(root.store[".zgroup"])["zarr_format"],
                           "data": data}
print(json.dumps(out))
"""


@pytest.fixture(scope="session")
def zarr2_python(tmp_path_factory):
    """A Python with zarr 2 and no Mango: ``MANGO_ZARR2_PYTHON`` (``.ci/run`` makes it, so in CI this never skips),
    else a virtual environment made here; skipped only when neither is possible (no network, no wheels)."""
    given = os.environ.get("MANGO_ZARR2_PYTHON")
    if given:
        return given  # a broken one fails the tests rather than skipping them
    venv = tmp_path_factory.mktemp("zarr2") / "venv"
    python = venv / "bin" / "python"
    try:
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True, timeout=300)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--timeout",
                        "30", "--retries", "1", "zarr<3", "numcodecs", "numpy"], check=True, capture_output=True,
                       text=True, timeout=600)  # fmt: skip
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as exc:
        detail = (getattr(exc, "stderr", None) or str(exc)).strip().splitlines()
        pytest.skip(f"MANGO_ZARR2_PYTHON is unset and no zarr 2 virtual environment can be created here "
                    f"({detail[-1] if detail else type(exc).__name__}); .ci/run makes one")  # fmt: skip
    return str(python)


def read_with_zarr2(python: str, stores: list[Path]) -> dict:
    p = subprocess.run([python, "-c", ZARR2_READER, *map(str, stores)], capture_output=True, text=True, timeout=300,
                       env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})  # fmt: skip
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).data).hexdigest()


def convert(sources, out, image_size=16):
    return convert_entities([str(s) for s in sources], out, EntityOptions(image_size=image_size, workers=1))


def stores(out: Path) -> list[Path]:
    return sorted(out.iterdir())


@pytest.fixture(scope="module")
def maniskill_ds(tmp_path_factory):
    """A two-arm dataset from a RoboFactory trajectory file: episodes of 5, 7 and 4 actions (6, 8 and 5 rows)."""
    root = tmp_path_factory.mktemp("dpx")
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [5, 7, 4], height=24, width=32)
    convert([src], root / "ds")
    return root / "ds"


def kept_rows(ends: np.ndarray, drop_final: bool) -> np.ndarray:
    keep = np.ones(int(ends[-1]), dtype=bool)
    if drop_final:
        keep[ends - 1] = False
    return keep


def test_zarr2_reads_the_export_as_diffusion_policy_does(maniskill_ds, tmp_path, zarr2_python):
    result = export_dp_zarr(open_dataset(str(maniskill_ds)), tmp_path / "dp")
    assert result["files"] == ["LiftBarrier-rf_Agent0_3.zarr", "LiftBarrier-rf_Agent1_3.zarr"]
    assert result["rows"] == 16 and result["dropped_rows"] == 3
    got = read_with_zarr2(zarr2_python, stores(tmp_path / "dp"))
    assert got["zarr"].startswith("2.")
    ds = open_dataset(str(maniskill_ds))
    keep = kept_rows(ds.episode_ends, drop_final=True)  # each trajectory's final observation is left out
    for k, path in enumerate(stores(tmp_path / "dp")):
        store = got["stores"][str(path)]
        assert store["episode_ends"] == [5, 12, 16] and store["episode_ends_dtype"] == "int64"
        assert store["zarr_format"] == 2 and sorted(store["data"]) == ["action", "head_camera", "state", "tcp_action"]
        obs, action = ds.array(f"data/agents/{k}/obs")[keep], ds.array(f"data/agents/{k}/action")[keep]
        image = ds.array(f"data/agents/{k}/image")[keep].transpose(0, 3, 1, 2)  # NHWC -> NCHW
        want = {"state": obs, "action": action, "tcp_action": action, "head_camera": image}
        for key, values in want.items():
            d = store["data"][key]
            assert (d["shape"], d["dtype"], d["sha256"]) == (list(values.shape), str(values.dtype), sha(values)), key
            assert d["chunks"] == [100, *values.shape[1:]] and d["filters"] is None
            assert d["compressor"] == {"id": "blosc", "cname": "zstd", "clevel": 3, "shuffle": 1, "blocksize": 0}
            assert d["stored"] == d["nchunks"]  # every chunk is in the store
        assert obs.shape == (16, 18) and image.shape == (16, 3, 16, 16)
        assert (np.abs(action).sum(axis=1) > 0).all()  # no zero-action (final observation) row is left


def test_convert_of_the_export_gives_back_each_agents_rows(maniskill_ds, tmp_path):
    """The round trip keeps, for every exported row, each agent's obs, action and image, and the episodes; a
    ManiSkill dataset's final observations (zero action) are the rows left out, so each episode is one row shorter
    and its new last row has no successor. Goals, rewards, success flags, global cameras and names are not kept."""
    export_dp_zarr(open_dataset(str(maniskill_ds)), tmp_path / "dp")
    m = convert(stores(tmp_path / "dp"), tmp_path / "back")
    a, b = open_dataset(str(maniskill_ds)), open_dataset(str(tmp_path / "back"))
    keep = kept_rows(a.episode_ends, drop_final=True)
    np.testing.assert_array_equal(b.episode_ends, a.episode_ends - np.arange(1, a.num_episodes + 1))
    for k in range(2):
        for x in ("obs", "action", "image"):
            np.testing.assert_array_equal(b.array(f"data/agents/{k}/{x}"), a.array(f"data/agents/{k}/{x}")[keep])
    assert a.array("data/valid")[keep].all()  # each exported row had a successor; its episode's last now has none
    np.testing.assert_array_equal(b.array("data/valid"), kept_rows(b.episode_ends, drop_final=True))
    assert m["dataset"]["env"] == "LiftBarrier-rf" and [x["name"] for x in m["agents"]] == ["Agent0", "Agent1"]
    assert not b.array("data/success").any() and m["params"]["global_cameras"] == []
    assert mango_data.validate(str(tmp_path / "back")).ok


def test_a_dp_zarr_dataset_round_trips_exactly(tmp_path, zarr2_python):
    """DP zarr -> Mango -> DP zarr gives RoboFactory's arrays back byte for byte (frames already S x S), and Mango ->
    DP zarr -> Mango the same dataset (same content_sha256): those files have no final observation to leave out."""
    original = helpers.robofactory_zarr(tmp_path / "zarr", [5, 6, 4], height=16, width=16)
    m1 = convert(original, tmp_path / "ds")
    result = export_dp_zarr(open_dataset(str(tmp_path / "ds")), tmp_path / "dp")
    assert result["dropped_rows"] == 0 and result["files"] == [p.name for p in original]
    ours, theirs = read_with_zarr2(zarr2_python, stores(tmp_path / "dp")), read_with_zarr2(zarr2_python, original)
    for mine, orig in zip(stores(tmp_path / "dp"), original, strict=True):
        a, b = ours["stores"][str(mine)], theirs["stores"][str(orig)]
        assert a["episode_ends"] == b["episode_ends"] == [5, 11, 15]
        assert {k: v["sha256"] for k, v in a["data"].items()} == {k: v["sha256"] for k, v in b["data"].items()}
    m2 = convert(stores(tmp_path / "dp"), tmp_path / "back")
    assert m2["content_sha256"] == m1["content_sha256"]


def test_chunks_equal_to_the_fill_value_are_written(tmp_path, zarr2_python):
    """zarr 3 skips a chunk of fill values unless told otherwise; RoboFactory's files and Mango's reader have every
    chunk, so an all-black camera and all-zero actions must still be stored."""
    src = helpers.robofactory_zarr(tmp_path / "zarr", [120, 90], height=8, width=8)
    zero = "import sys, zarr\nfor p in sys.argv[1:]:\n    g = zarr.open(p, 'r+')\n    for k in ('head_camera', " \
           "'action', 'state'):\n        g['data'][k][:] = 0\n"  # zarr 2, as RoboFactory writes: every chunk stored
    subprocess.run([zarr2_python, "-c", zero, *map(str, src)], check=True, timeout=300)
    convert(src, tmp_path / "ds", image_size=8)
    export_dp_zarr(open_dataset(str(tmp_path / "ds")), tmp_path / "dp")
    got = read_with_zarr2(zarr2_python, stores(tmp_path / "dp"))
    for store in got["stores"].values():
        assert all(d["stored"] == d["nchunks"] == 3 for d in store["data"].values())
    convert(stores(tmp_path / "dp"), tmp_path / "back", image_size=8)  # Mango's reader refuses a missing chunk


def test_some_episodes(maniskill_ds, tmp_path):
    result = export_dp_zarr(open_dataset(str(maniskill_ds)), tmp_path / "dp", episodes=[2, 0])
    assert result["files"] == ["LiftBarrier-rf_Agent0_2.zarr", "LiftBarrier-rf_Agent1_2.zarr"]
    g = zarr.open_group(str(tmp_path / "dp" / result["files"][1]), mode="r")
    ds = open_dataset(str(maniskill_ds))
    assert g["meta/episode_ends"][...].tolist() == [5, 9]
    want = np.concatenate([ds.array("data/agents/1/obs")[0:5], ds.array("data/agents/1/obs")[14:18]])
    np.testing.assert_array_equal(g["data/state"][...], want)
    mark = g.attrs["mango"]
    assert mark["episodes"] == [0, 2] and mark["agent_name"] == "panda-1" and mark["final_observation_dropped"]
    assert mark["content_sha256"] == ds.content_sha256
    with pytest.raises(MangoError, match=r"has episodes 0\.\.2 \(got \[7\]\)"):
        export_dp_zarr(ds, tmp_path / "x", episodes=[7])


def test_what_cannot_be_exported_is_refused_in_one_line(tmp_path):
    npz = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [30, 40])
    convert_joint(npz, tmp_path / "ant", ConvertOptions("2x4"))
    zs = helpers.robofactory_zarr(tmp_path / "zarr", [4, 5])
    convert(zs, tmp_path / "noimg", image_size=0)
    for ds, message in ((tmp_path / "ant", "a joint-control dataset"), (tmp_path / "noimg", "have no camera images")):
        with pytest.raises(MangoError, match=message) as err:
            export_dp_zarr(open_dataset(str(ds)), tmp_path / "out")
        assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


def test_force_replaces_only_a_previous_export(maniskill_ds, tmp_path):
    ds = open_dataset(str(maniskill_ds))
    out = tmp_path / "dp"
    export_dp_zarr(ds, out)
    with pytest.raises(MangoError, match="already exists and is not empty; pass --force"):
        export_dp_zarr(ds, out)
    export_dp_zarr(ds, out, episodes=[1], force=True)
    assert [p.name for p in stores(out)] == ["LiftBarrier-rf_Agent0_1.zarr", "LiftBarrier-rf_Agent1_1.zarr"]
    (out / "LiftBarrier-rf_Agent0_1.zarr" / "data" / "notes.txt").write_text("mine")
    with pytest.raises(MangoError, match=r"notes\.txt: is not part of a Mango dp-zarr export.*even with --force"):
        export_dp_zarr(ds, out, force=True)
    assert (out / "LiftBarrier-rf_Agent0_1.zarr" / "data" / "notes.txt").exists()
    with pytest.raises(MangoError, match="is not one of a dp-zarr export's"):
        export_dp_zarr(ds, maniskill_ds, force=True)  # a Mango dataset is not an export
    other = tmp_path / "other" / "LiftBarrier-rf_Agent0_1.zarr"
    other.mkdir(parents=True)  # named like one, but not marked as Mango's
    (other / ".zgroup").write_text('{"zarr_format": 2}')
    (other / ".zattrs").write_text("{}")
    with pytest.raises(MangoError, match="has no Mango dp-zarr export mark"):
        export_dp_zarr(ds, other.parent, force=True)
    (tmp_path / "file").write_text("x")
    with pytest.raises(MangoError, match="exists and is not a directory"):
        export_dp_zarr(ds, tmp_path / "file", force=True)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary directory left behind


def test_output_follows_the_umask(maniskill_ds, tmp_path):
    old = os.umask(0o027)
    try:
        export_dp_zarr(open_dataset(str(maniskill_ds)), tmp_path / "dp")
    finally:
        os.umask(old)
    modes = {p.stat().st_mode & 0o777 for p in [tmp_path / "dp", *(tmp_path / "dp").rglob("*")] if p.is_dir()}
    assert modes == {0o750}
    assert {p.stat().st_mode & 0o777 for p in (tmp_path / "dp").rglob("*") if p.is_file()} == {0o640}


def test_cli(maniskill_ds, tmp_path):
    def mango(*args):
        return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True,
                              text=True, env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip

    p = mango("export", maniskill_ds, "--format", "dp-zarr", "--out", tmp_path / "dp", "--episodes", "0,1")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(f"wrote {tmp_path / 'dp'}: LiftBarrier-rf_Agent0_2.zarr, LiftBarrier-rf_Agent1_2.zarr "
                               "(12 rows of 2 episode(s); each episode's final observation")  # fmt: skip
    p = mango("export", maniskill_ds, "--format", "dp-zarr", "--out", tmp_path / "dp2", "--rate", "5")
    assert p.returncode == 1 and "--rate applies to --format mcap and lerobot; a dp-zarr export has no clock" \
        in p.stderr and "Traceback" not in p.stderr
    p = mango("export", maniskill_ds, "--format", "dp-zarr", "--out", tmp_path / "dp")
    assert p.returncode == 1 and len(p.stderr.strip().splitlines()) == 1 and "pass --force" in p.stderr
    assert "dp-zarr" in mango("export", "--help").stdout


def test_values_that_do_not_match_the_manifest_are_not_exported(maniskill_ds, tmp_path):
    import shutil

    shutil.copytree(maniskill_ds, tmp_path / "ds")
    z = zarr.open_array(str(tmp_path / "ds" / "shards" / "shard-00000.zarr" / "data" / "agents" / "1" / "image"),
                        mode="r+")  # fmt: skip
    z[3, 0, 0, 0] = 255 - z[3, 0, 0, 0]  # a valid chunk with other values
    with pytest.raises(MangoError, match=r"data/agents/1/image does not match the manifest's checksum"):
        export_dp_zarr(open_dataset(str(tmp_path / "ds")), tmp_path / "dp")
    assert not (tmp_path / "dp").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
