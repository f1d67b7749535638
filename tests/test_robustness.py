"""Robustness of writes: readers of a dataset being replaced with --force never see a mix of two versions;
interrupted multi-shard conversions resume (--resume) from the shards they finished."""

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import mango_data
from mango_data.convert.joint import ConvertOptions, convert
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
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
    assert fmt.manifest_content_sha256({**ds.manifest, "arrays": arrays}) == ds.content_sha256
    return ds.content_sha256


def test_readers_of_a_dataset_replaced_with_force_never_see_a_mix(tmp_path):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [500] * 40)  # 20k rows
    out = tmp_path / "ds"
    versions = {convert(src, tmp_path / f"ref-{s}", ConvertOptions("2x4", seed=s, shard_rows=5000))["content_sha256"]
                for s in (1, 2)}  # fmt: skip
    convert(src, out, ConvertOptions("2x4", seed=2, shard_rows=5000))
    stop = tmp_path / "stop"  # the reader has read both versions whole: the writer may stop
    # At least 4 replacements, then on until the reader has seen both versions (a loaded machine may read more slowly
    # than it converts, so a fixed count could leave one version never read whole), with a short random pause after
    # each replacement; readers still overlap every replacement, which is what is tested.
    replace = ("import pathlib, random, time\n"
               "from mango_data.convert.joint import ConvertOptions, convert\n"
               "rng = random.Random(0)\n"
               "for i in range(60):\n"
               f"    if i >= 4 and pathlib.Path({str(stop)!r}).exists():\n"
               "        break\n"
               f"    convert({str(src)!r}, {str(out)!r}, ConvertOptions('2x4', seed=1 + i % 2, shard_rows=5000, "
               "workers=1, force=True))\n"
               "    time.sleep(rng.uniform(0.0, 0.5))\n")  # fmt: skip
    seen: list[str] = []
    wrong: list[str] = []
    done = threading.Event()

    def reader() -> None:
        while not done.is_set():
            try:
                seen.append(_read_whole(str(out)))
                if versions <= set(seen):
                    stop.touch()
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


# ---- --resume ----


def _interrupt_after(monkeypatch, finished: int) -> None:
    """Make the next conversion stop like a Ctrl-C once ``finished`` shards are complete."""
    from mango_data.format.staging import Staging

    done = Staging.done

    def stop(self, index, entry):
        done(self, index, entry)
        if len(self.written) == finished:
            raise KeyboardInterrupt

    monkeypatch.setattr(Staging, "done", stop)


def _events(out, options, src=None):
    got = []
    manifest = convert(src, out, options, on_shard=lambda i, e: got.append(e))
    return manifest, got


def _files(shard_dir):
    return {p.relative_to(shard_dir): (p.stat().st_ino, p.stat().st_mtime_ns) for p in shard_dir.rglob("*")
            if p.is_file()}  # fmt: skip


def _same_dataset(a, b) -> None:
    ma, mb = mango_data.open(str(a)).manifest, mango_data.open(str(b)).manifest
    assert ma["content_sha256"] == mb["content_sha256"] and ma["arrays"] == mb["arrays"]  # decoded bytes identical
    assert [s["arrays"] for s in ma["shards"]] == [s["arrays"] for s in mb["shards"]]
    assert mango_data.validate(str(a)).ok


def test_a_killed_conversion_resumes_from_its_finished_shards(tmp_path):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [500] * 160)  # 80k rows
    out, ref = tmp_path / "ds", tmp_path / "ref"
    convert(src, ref, ConvertOptions("2x4", shard_rows=8000))  # 10 shards
    cmd = [sys.executable, "-m", "mango_data.cli", "convert", str(src), "-f", "2x4", "--out", str(out),
           "--shard-rows", "8000", "--workers", "1"]  # fmt: skip
    done = tmp_path / ".ds.partial" / "done"
    p = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while p.poll() is None and len(list(done.glob("*.json")) if done.exists() else []) < 3:
        time.sleep(0.002)
    p.kill()
    assert p.wait() == -signal.SIGKILL, "the conversion finished before it could be killed"
    assert not out.exists()
    finished = sorted(int(r.stem.split("-")[1]) for r in done.glob("*.json"))
    assert 3 <= len(finished) < 10
    before = {i: _files(tmp_path / ".ds.partial" / "dataset" / fmt.shard_path(i)) for i in finished}

    r = subprocess.run([*cmd, "--resume"], env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert f"resumed: {len(finished)} of 10 shard(s) reused" in r.stdout
    _same_dataset(out, ref)
    for i in finished:  # the very files the killed run wrote: same inodes, untouched since
        assert _files(out / fmt.shard_path(i)) == before[i]
    assert not (tmp_path / ".ds.partial").exists()


def test_resume_reuses_only_verified_shards(tmp_path, monkeypatch):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [100] * 40)
    out, ref = tmp_path / "ds", tmp_path / "ref"
    convert(src, ref, ConvertOptions("2x4", shard_rows=800))  # 5 shards
    with monkeypatch.context() as m:
        _interrupt_after(m, 4)
        with pytest.raises(KeyboardInterrupt):
            convert(src, out, ConvertOptions("2x4", shard_rows=800))
    staged = tmp_path / ".ds.partial" / "dataset"
    chunk = next(p for p in sorted((staged / fmt.shard_path(0) / "data" / "state").rglob("*")) if p.is_file()
                 and p.name != "zarr.json")  # fmt: skip
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0x10  # same size, other bytes: only decoding and the checksum tell
    chunk.write_bytes(bytes(raw))
    next(p for p in (staged / fmt.shard_path(1) / "data" / "action").rglob("*") if p.is_file()).unlink()
    (staged / fmt.shard_path(2) / "data" / "reward" / "zarr.json").write_text("{}")

    _, events = _events(out, ConvertOptions("2x4", shard_rows=800, resume=True), src)
    assert events == ["written", "written", "written", "reused", "written"]
    _same_dataset(out, ref)


def test_resume_refuses_another_conversion_and_keeps_it(tmp_path, monkeypatch):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [100] * 20)
    out = tmp_path / "ds"
    with monkeypatch.context() as m:
        _interrupt_after(m, 1)
        with pytest.raises(KeyboardInterrupt):
            convert(src, out, ConvertOptions("2x4", shard_rows=500))
    record = tmp_path / ".ds.partial" / "conversion.json"
    for options, what in [
        (ConvertOptions("2x4", seed=3, shard_rows=500, resume=True), r"parameters \(seed\)"),
        (ConvertOptions("4x2", shard_rows=500, resume=True), r"agents, arrays, parameters \(factorization\)"),
        (ConvertOptions("2x4", shard_rows=700, resume=True), r"shard plan \(--shard-rows\)"),
    ]:
        with pytest.raises(MangoError, match=f"^{record}: the interrupted conversion there had other {what}; run "
                                             "without --resume to start over$"):  # fmt: skip
            convert(src, out, options)
    other = helpers.uneven_episodes(tmp_path / "other" / src.name, [100] * 20, seed=1)
    with pytest.raises(MangoError, match="had other source files"):
        convert(other, out, ConvertOptions("2x4", shard_rows=500, resume=True))
    assert not out.exists() and record.exists()  # refusing left the interrupted conversion as it was
    _, events = _events(out, ConvertOptions("2x4", shard_rows=500, resume=True), src)
    assert events == ["reused", "written", "written", "written"]
    with pytest.raises(MangoError, match="--resume needs a local --out"):
        convert(src, "memory://mango-test/ds", ConvertOptions("2x4", resume=True))


def test_without_resume_an_interrupted_conversion_starts_over(tmp_path, monkeypatch):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [100] * 20)
    out = tmp_path / "ds"
    with monkeypatch.context() as m:
        _interrupt_after(m, 2)
        with pytest.raises(KeyboardInterrupt):
            convert(src, out, ConvertOptions("2x4", shard_rows=500))
    assert (tmp_path / ".ds.partial" / "done").exists() and not out.exists()
    _, events = _events(out, ConvertOptions("2x4", shard_rows=500, seed=1), src)
    assert events == ["written"] * 4
    assert mango_data.validate(str(out)).ok and not (tmp_path / ".ds.partial").exists()


def test_an_interrupted_manipulation_conversion_resumes(tmp_path, monkeypatch):
    from mango_data.convert.entities import EntityOptions, convert_entities

    h5 = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", [20] * 6)  # 126 rows
    options = EntityOptions(image_size=8, shard_rows=50, workers=2)
    convert_entities([h5], tmp_path / "ref", options)
    with monkeypatch.context() as m:
        _interrupt_after(m, 1)
        with pytest.raises(KeyboardInterrupt):
            convert_entities([h5], tmp_path / "ds", options)
    events = []
    convert_entities([h5], tmp_path / "ds", EntityOptions(image_size=8, shard_rows=50, workers=2, resume=True),
                     on_shard=lambda i, e: events.append(e))  # fmt: skip
    assert events == ["reused", "written", "written"]
    _same_dataset(tmp_path / "ds", tmp_path / "ref")
