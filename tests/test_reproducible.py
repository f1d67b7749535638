"""Byte-reproducible outputs (issue 31, item 1): the same command on the same input writes the same bytes, every file
of the output directory, manifest.json included, whatever the time, the working directory or the folder the input
sits in; lock files record paths relative to themselves, so a committed lock verifies in another clone.

The commands run as a user runs them: the real console script in a subprocess."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import fsspec
import pytest

import mango_data
from mango_data.convert.joint import ConvertOptions, convert
from mango_data.format.lock import lock_entry, verify
from tests import helpers

ENV = {k: v for k, v in os.environ.items() if k != "SOURCE_DATE_EPOCH"} | {"MANGO_OFFLINE": "1", "MUJOCO_GL": "egl"}
NAME = "antmaze-medium-navigate-v0.npz"


def mango(*args, cwd: Path, env: dict | None = None, stdout=None) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], cwd=cwd, env=env or ENV,
                       stdout=stdout or subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=300)  # fmt: skip
    return p


def ok(p: subprocess.CompletedProcess) -> str:
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    return p.stdout


def tree(root: Path) -> dict[str, bytes | None]:
    """Every entry under ``root`` by its relative path: a file's bytes, None for a directory."""
    return {p.relative_to(root).as_posix(): (None if p.is_dir() else p.read_bytes()) for p in sorted(root.rglob("*"))}


def assert_same_tree(a: Path, b: Path) -> None:
    ta, tb = tree(a), tree(b)
    assert sorted(ta) == sorted(tb)
    differ = [name for name in ta if ta[name] != tb[name]]
    assert not differ, f"files that differ between {a} and {b}: {differ}"


def test_convert_and_curate_twice_give_the_same_bytes(sim_root, tmp_path):
    """Two conversions of the same OGBench file, copied into two different folders, run from two different working
    directories (one with relative paths, one with absolute), more than a second apart: every file of the two
    outputs is the same, and so is every file of what split and subsample make of them."""
    one, two = tmp_path / "one", tmp_path / "elsewhere" / "two"
    for root, where in ((one, "in"), (two, "data/raw")):
        helpers.simulated_npz(sim_root, dest=root / where / NAME)
        (root / "work").mkdir(parents=True)
    ok(mango("convert", f"../in/{NAME}", "-f", "2x4", "--seed", 1, "--out", "../out/ds", "--quiet", cwd=one / "work"))
    time.sleep(1.1)  # the manifest's old "created" had a resolution of one second
    ok(mango("convert", two / "data/raw" / NAME, "-f", "2x4", "--seed", 1, "--out", two / "out" / "ds", "--quiet",
             cwd=two / "work"))  # fmt: skip
    assert_same_tree(one / "out" / "ds", two / "out" / "ds")
    text = (one / "out" / "ds" / "manifest.json").read_text()
    m = json.loads(text)
    assert "created" not in m and str(tmp_path) not in text
    size = (one / "in" / NAME).stat().st_size
    assert m["source"] == [{"name": NAME, "sha256": m["source"][0]["sha256"], "bytes": size, "format": "ogbench-npz"}]
    assert mango_data.validate(str(two / "out" / "ds")).ok

    for root, ds in ((one, "../out/ds"), (two, str(two / "out" / "ds"))):
        ok(mango("split", ds, "--fractions", "0.5,0.5", "--names", "train,val", "--seed", 2, "--out", "../parts",
                 cwd=root / "work"))  # fmt: skip
        ok(mango("subsample", ds, "--episodes", 3, "--seed", 4, "--out", "../sub", cwd=root / "work"))
        time.sleep(1.1)
    for part in ("parts", "sub"):
        assert_same_tree(one / part, two / part)
        assert str(tmp_path) not in "".join(p.read_text() for p in (one / part).rglob("manifest.json"))


def test_source_date_epoch_sets_the_creation_time_and_nothing_else(tmp_path):
    src = helpers.uneven_episodes(tmp_path / NAME, [20, 30])
    ok(mango("convert", src, "-f", "2x4", "--out", "plain/ds", "--quiet", cwd=tmp_path))
    ok(mango("convert", src, "-f", "2x4", "--out", "dated/ds", "--quiet", cwd=tmp_path,
             env={**ENV, "SOURCE_DATE_EPOCH": "1700000000"}))  # fmt: skip
    plain, dated = (json.loads((tmp_path / d / "ds" / "manifest.json").read_text()) for d in ("plain", "dated"))
    assert "created" not in plain and dated.pop("created") == "2023-11-14T22:13:20+00:00"
    assert dated == plain  # the same content_sha256, the same everything else
    assert "created 2023-11-14T22:13:20+00:00" in ok(mango("inspect", "dated/ds", cwd=tmp_path))
    assert "created" not in ok(mango("inspect", "plain/ds", cwd=tmp_path))
    assert_same_tree(tmp_path / "plain" / "ds" / "shards", tmp_path / "dated" / "ds" / "shards")
    empty = ok(mango("convert", src, "-f", "2x4", "--out", "empty/ds", "--quiet", cwd=tmp_path,
                     env={**ENV, "SOURCE_DATE_EPOCH": ""}))  # fmt: skip
    assert empty and "created" not in json.loads((tmp_path / "empty" / "ds" / "manifest.json").read_text())
    for bad in ("17e8", "-1", " 1700000000", "99999999999999", "9" * 5000, "１７"):
        p = mango("convert", src, "-f", "2x4", "--out", "bad/ds", "--quiet", cwd=tmp_path,
                  env={**ENV, "SOURCE_DATE_EPOCH": bad})  # fmt: skip
        errors = [line for line in p.stderr.splitlines() if line.startswith("Error:")]
        assert p.returncode == 1 and "Traceback" not in p.stderr and len(errors) == 1, p.stderr
        assert "SOURCE_DATE_EPOCH=" in errors[0] and "not a whole number of seconds" in errors[0]
        assert not (tmp_path / "bad").exists()  # refused before anything was written


def test_content_sha256_is_what_it_was_before_paths_and_times_left_the_manifest(tmp_path):
    """The hashed bytes did not change: the same inputs give the content_sha256 that mango-data gave when manifests
    still held a creation time and absolute paths (same versions of numpy and zarr)."""
    src = helpers.uneven_episodes(tmp_path / NAME, [40, 50, 30, 60])
    assert convert(src, tmp_path / "a", ConvertOptions("2x4"))["content_sha256"] == (
        "0b351ac809491a274b561fe01873d208cb805f87de282702644a427e17d71ffa")  # fmt: skip
    assert convert(src, tmp_path / "b", ConvertOptions("4x2", seed=3))["content_sha256"] == (
        "815d25aa7ba2ef11a831c0acc853b56bad172aba027e145bf5843ecbfc207bc2")  # fmt: skip


def test_a_manifest_with_a_creation_time_and_absolute_paths_still_reads(tmp_path):
    """Manifests written before this change (a "created" time, each source's absolute "path") load, validate, show,
    lock and verify as before; what is curated from one records no path."""
    src = helpers.uneven_episodes(tmp_path / NAME, [20, 30, 25])
    ds = tmp_path / "old"
    convert(src, ds, ConvertOptions("2x4"))
    m = json.loads((ds / "manifest.json").read_text())
    m["source"][0] = {"name": NAME, "path": str(src.resolve()), **m["source"][0]}
    m["created"] = "2026-12-12T20:00:00+00:00"
    (ds / "manifest.json").write_text(json.dumps(m, indent=1) + "\n")
    assert mango_data.validate(str(ds)).ok and mango_data.validate(str(ds), deep=True).ok
    assert mango_data.open(str(ds)).content_sha256 == m["content_sha256"]
    assert "created 2026-12-12T20:00:00+00:00" in ok(mango("inspect", ds, cwd=tmp_path))
    (tmp_path / "mango.lock").write_text(ok(mango("lock", "old", cwd=tmp_path)))
    assert ok(mango("verify", ds, "--lock", "mango.lock", cwd=tmp_path)).startswith("ok:")
    ok(mango("subsample", ds, "--episodes", 2, "--out", tmp_path / "sub", cwd=tmp_path))
    sub = json.loads((tmp_path / "sub" / "manifest.json").read_text())
    assert sub["source"] == [{k: v for k, v in m["source"][0].items() if k != "path"}] and "created" not in sub


def test_a_lock_file_verifies_after_its_folder_is_copied_elsewhere(tmp_path):
    """A lock written in one folder (by --lock, by >> redirection and from the lock's own directory) records paths
    relative to itself; after the whole folder is copied elsewhere and the original removed, each dataset verifies
    against it from yet another working directory, two datasets of one name told apart by their paths."""
    repo = tmp_path / "repo"
    src = helpers.uneven_episodes(repo / "raw" / NAME, [20, 30, 25])
    for part, seed in (("a", 1), ("b", 2)):
        ok(mango("convert", src, "-f", "2x4", "--seed", seed, "--out", repo / "data" / part / "train", "--quiet",
                 cwd=tmp_path))  # fmt: skip
    lock = repo / "locks" / "mango.lock"
    lock.parent.mkdir()
    assert "pinned train" in ok(mango("lock", repo / "data" / "a" / "train", "--lock", lock, cwd=tmp_path))
    with open(lock, "a") as appended:  # mango-data lock DIR >> locks/mango.lock
        ok(mango("lock", "data/b/train", cwd=repo, stdout=appended))
    (repo / "mango.lock").write_text(ok(mango("lock", "data/a/train", cwd=repo)) +  # run where the lock file is
                                     ok(mango("lock", "data/b/train", cwd=repo)))  # fmt: skip
    pins = tomllib.loads(lock.read_text())["dataset"]
    redirected = "../data/b/train" if os.path.isdir("/proc/self/fd") else "data/b/train"  # else: the cwd's
    assert [p["path"] for p in pins] == ["../data/a/train", redirected]
    assert [p["path"] for p in tomllib.loads((repo / "mango.lock").read_text())["dataset"]] == [
        "data/a/train",
        "data/b/train",
    ]
    assert str(tmp_path) not in lock.read_text() + (repo / "mango.lock").read_text()

    clone = tmp_path / "elsewhere" / "clone"
    shutil.copytree(repo, clone)
    shutil.rmtree(repo)
    other = tmp_path / "cwd"
    other.mkdir()
    for lock_file in (clone / "locks" / "mango.lock", clone / "mango.lock"):
        for part in ("a", "b"):
            out = ok(mango("verify", clone / "data" / part / "train", "--lock", lock_file, cwd=other))
            assert out.startswith(f"ok: {clone / 'data' / part / 'train'}")
        rel = os.path.relpath(clone / "data" / "a" / "train", other)
        assert ok(mango("verify", rel, "--lock", os.path.relpath(lock_file, other), cwd=other)).startswith("ok:")
    # the pins still tell the two apart: a copy at a third place is neither
    shutil.copytree(clone / "data" / "a" / "train", other / "train")
    p = mango("verify", "train", "--lock", clone / "mango.lock", cwd=other)
    assert p.returncode == 1 and "pins 2 datasets named 'train'" in p.stderr and "none at train" in p.stderr
    # a pin of b's hash at a's path fails: the path chose the pin
    swapped = (
        (clone / "mango.lock").read_text().replace("data/a/train", "data/x").replace("data/b/train", "data/a/train")
    )
    (clone / "swapped.lock").write_text(swapped)
    p = mango("verify", clone / "data" / "a" / "train", "--lock", clone / "swapped.lock", cwd=other)
    assert p.returncode == 1 and "differs from" in p.stderr


def test_lock_records_urls_as_given_and_refuses_a_file_that_is_not_a_lock(tmp_path):
    src = helpers.uneven_episodes(tmp_path / NAME, [20, 30])
    url = "memory://mango-lock-test/ds"
    try:
        convert(src, url, ConvertOptions("2x4"))
        entry = lock_entry(url, tmp_path)
        assert tomllib.loads(entry)["dataset"][0]["path"] == url
        (tmp_path / "mango.lock").write_text(entry)
        assert verify(url, tmp_path / "mango.lock").ok
    finally:
        fsspec.filesystem("memory").rm("/mango-lock-test", recursive=True)
    convert(src, tmp_path / "ds", ConvertOptions("2x4"))
    notes = tmp_path / "notes.txt"
    notes.write_text("not = [toml")
    p = mango("lock", "ds", "--lock", notes, cwd=tmp_path)
    errors = [line for line in p.stderr.splitlines() if line.startswith("Error:")]
    assert p.returncode == 1 and "Traceback" not in p.stderr and len(errors) == 1 and "not valid TOML" in errors[0]
    assert notes.read_text() == "not = [toml"  # untouched
    p = mango("lock", "ds", "--lock", "memory://x/mango.lock", cwd=tmp_path)
    assert p.returncode == 1 and "must be a local path, not a URL" in p.stderr


@pytest.mark.parametrize("where", ["no-newline", "missing"])
def test_lock_appends_to_a_lock_file_or_makes_one(tmp_path, where):
    src = helpers.uneven_episodes(tmp_path / NAME, [20, 30])
    convert(src, tmp_path / "x" / "ds", ConvertOptions("2x4"))
    lock = tmp_path / "mango.lock"
    if where == "no-newline":
        lock.write_text('# pinned datasets\n[[dataset]]\nname = "other"\ncontent_sha256 = "00"')
    ok(mango("lock", "x/ds", "--lock", "mango.lock", cwd=tmp_path))
    pins = tomllib.loads(lock.read_text())["dataset"]
    assert pins[-1]["path"] == "x/ds" and len(pins) == (2 if where == "no-newline" else 1)
    assert ok(mango("verify", "x/ds", "--lock", "mango.lock", cwd=tmp_path)).startswith("ok:")
