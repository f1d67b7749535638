"""Robustness of writes: readers of a dataset being replaced with --force never see a mix of two versions;
interrupted multi-shard conversions resume (--resume) from the shards they finished."""

import hashlib
import os
import subprocess
import sys
import threading

import numpy as np
import pytest

import mango_data
from mango_data import format as fmt
from mango_data.convert import ConvertOptions, convert
from mango_data.errors import MangoError
from tests import helpers

ENV = {**os.environ, "MANGO_OFFLINE": "1", "MUJOCO_GL": "egl"}
REPLACED = "was replaced while being read"


def _read_whole(path: str) -> str:
    """Open the dataset, read every array and check each against the manifest opened; its content_sha256."""
    ds = mango_data.open(path)
    arrays = {}
    for name in ds.array_names:
        data = ds.array(name)
        entry = ds.manifest["arrays"][name]
        digest = hashlib.sha256(np.ascontiguousarray(data).data).hexdigest()
        assert digest == entry["sha256"], f"{name} is not the one of the manifest read"
        arrays[name] = {**entry, "sha256": digest}
    assert fmt.content_sha256(ds.manifest["params"], ds.manifest["agents"], arrays) == ds.content_sha256
    return ds.content_sha256


def test_readers_of_a_dataset_replaced_with_force_never_see_a_mix(tmp_path):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [500] * 40)  # 20k rows
    out = tmp_path / "ds"
    versions = {convert(src, tmp_path / f"ref-{s}", ConvertOptions("2x4", seed=s, shard_rows=5000))["content_sha256"]
                for s in (1, 2)}  # fmt: skip
    convert(src, out, ConvertOptions("2x4", seed=2, shard_rows=5000))
    replace = ("from mango_data.convert import ConvertOptions, convert\n"
               f"for seed in (1, 2, 1, 2):\n"
               f"    convert({str(src)!r}, {str(out)!r}, ConvertOptions('2x4', seed=seed, shard_rows=5000, "
               "workers=1, force=True))\n")  # fmt: skip
    seen: list[str] = []
    wrong: list[str] = []
    done = threading.Event()

    def reader() -> None:
        while not done.is_set():
            try:
                seen.append(_read_whole(str(out)))
            except MangoError as exc:  # the one error a reader may get: it opened the version being replaced
                if REPLACED not in str(exc):
                    wrong.append(str(exc))
            except AssertionError as exc:  # arrays of another version than the manifest's
                wrong.append(str(exc))

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        writer = subprocess.run([sys.executable, "-c", replace], env=ENV, capture_output=True, text=True)
    finally:
        done.set()
        thread.join()
    assert writer.returncode == 0, writer.stderr
    assert not wrong, wrong
    assert set(seen) == versions  # both versions were read whole, nothing else
    assert _read_whole(str(out)) in versions


def test_a_reader_of_a_replaced_dataset_gets_one_line(tmp_path):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [50] * 6)
    out = tmp_path / "ds"
    convert(src, out, ConvertOptions("2x4", shard_rows=100))
    ds = mango_data.open(str(out))
    first = ds.array("data/state")
    convert(src, out, ConvertOptions("2x4", seed=1, shard_rows=100, force=True))
    with pytest.raises(MangoError, match=f"{out}: {REPLACED}"):
        ds.array("data/goal")
    assert mango_data.validate(str(out)).ok
    np.testing.assert_array_equal(mango_data.open(str(out)).array("data/state"), first)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # the old version is gone
