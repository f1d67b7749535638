"""Fuzzing with *semantic and filesystem* mutations, beside the byte mutations of ``test_readers.py``: a source
replaced by a FIFO, a link to a FIFO, a dangling link or a directory; declared-size bombs (an npy header's shape, a
zip member's size, an HDF5 dataset's shape, a zarr ``.zarray`` shape, a Blosc header, an MCAP chunk's size);
hostile names (cameras, agent names, embedded camera lists with ``..`` or ``/``); non-finite numbers (NaN, inf,
1e39 in float64 data). Every case ends in success or Mango's one-line error (never another exception, never a
hang: a watchdog fails the case after ``WATCHDOG`` seconds), and an output is either absent or a whole dataset
that validates. CI runs ``MANGO_FUZZ_EXAMPLES`` cases per target (default 12)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import struct
import zipfile
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import mango_data
from mango_data.errors import MangoError
from tests import helpers
from tests.fuzz.test_readers import FUZZ

WATCHDOG = 60
FS_KINDS = ["fifo", "link-to-fifo", "dangling-link", "directory", "link-to-copy"]
HOSTILE = ["..", ".", "../../evil", "/abs", "a/b", "a\\b", " x", "e\nvil", ""]
BAD_NUMBERS = [float("nan"), float("inf"), -float("inf"), 1e39, -1e300]


class Hang(Exception):
    pass


@contextmanager
def watchdog(seconds: int = WATCHDOG):
    def fire(signum, frame):
        raise Hang(f"no answer after {seconds} s (blocked on a FIFO?)")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def outcome(fn, *args, out: Path | None = None) -> str:
    """Run ``fn(*args)``: 'ok' or 'refused' (a one-line MangoError); an output is absent or whole and valid."""
    with watchdog():
        try:
            fn(*args)
            result = "ok"
        except MangoError as exc:
            assert "\n" not in str(exc), str(exc)
            result = "refused"
    if out is not None:
        if result == "refused":
            assert not out.exists(), "half-written output"
        else:
            report = mango_data.validate(str(out))
            assert report.ok, report.problems
    return result


def replace_path(path: Path, kind: str, work: Path) -> None:
    """Put a filesystem oddity where ``path`` was."""
    keep = work / f"copy-{path.name}"
    if path.is_dir():
        shutil.copytree(path, keep)
        shutil.rmtree(path)
    else:
        shutil.copyfile(path, keep)
        path.unlink()
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "link-to-fifo":
        os.mkfifo(work / "a-fifo")
        path.symlink_to(work / "a-fifo")
    elif kind == "dangling-link":
        path.symlink_to(work / "nothing-here")
    elif kind == "directory":
        path.mkdir()
    else:
        path.symlink_to(keep)


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    from mango_data.convert.joint import ConvertOptions, convert
    from mango_data.curation.export import export_mcap

    root = tmp_path_factory.mktemp("semantic-originals")
    npz = helpers.uneven_episodes(root / "antmaze-medium-navigate-v0.npz", [20, 30, 25])
    h5 = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [4, 6])
    zarrs = helpers.robofactory_zarr(root / "zarr", [4, 5])
    convert(npz, root / "ds", ConvertOptions("2x4"))
    export_mcap(mango_data.open(str(root / "ds")), root / "ds.mcap")
    log = helpers.robot_log_mcap(root / "log.mcap")
    mapping = root / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="topic"))
    return {"npz": npz, "h5": h5, "zarr": zarrs, "mcap": root / "ds.mcap", "log": log, "mapping": mapping}


def fresh(work: Path) -> Path:
    for p in list(work.iterdir()):
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    return work


# ---- OGBench .npz ----


def _npz_members(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def _raw_npy(arr: np.ndarray, shape: tuple) -> bytes:
    import io

    b = io.BytesIO()
    np.lib.format.write_array_header_1_0(b, {"descr": np.lib.format.dtype_to_descr(arr.dtype), "fortran_order": False,
                                             "shape": shape})  # fmt: skip
    return b.getvalue() + arr.tobytes()


npz_mutations = st.one_of(
    st.tuples(st.just("fs"), st.sampled_from(FS_KINDS)),
    st.tuples(st.just("header"), st.sampled_from(["observations", "actions", "terminals"]), st.integers(2, 10**9)),
    st.tuples(st.just("zipsize"), st.sampled_from(["observations", "actions", "terminals"]), st.integers(2, 10**6)),
    st.tuples(st.just("number"), st.sampled_from(["observations", "actions"]), st.integers(0, 74),
              st.sampled_from(BAD_NUMBERS)),
)


def apply_npz(src: Path, work: Path, mutation) -> Path:
    path = work / src.name
    shutil.copyfile(src, path)
    kind = mutation[0]
    if kind == "fs":
        replace_path(path, mutation[1], work)
    elif kind == "header":
        key, factor = mutation[1], mutation[2]
        path.unlink()
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
            for k, v in _npz_members(src).items():
                z.writestr(f"{k}.npy", _raw_npy(v, (v.shape[0] * factor, *v.shape[1:]) if k == key else v.shape))
    elif kind == "zipsize":
        data = bytearray(path.read_bytes())
        name = f"{mutation[1]}.npy".encode()
        at = data.rfind(b"PK\x01\x02")
        while at >= 0:
            n = struct.unpack_from("<H", data, at + 28)[0]
            if data[at + 46 : at + 46 + n] == name:
                size = struct.unpack_from("<I", data, at + 24)[0]
                struct.pack_into("<I", data, at + 24, min(size * mutation[2], 2**32 - 1))
                break
            at = data.rfind(b"PK\x01\x02", 0, at)
        path.write_bytes(bytes(data))
    else:
        arrays = {k: v.astype(np.float64) if k in ("observations", "actions") else v
                  for k, v in _npz_members(src).items()}  # fmt: skip
        arrays[mutation[1]][mutation[2], 0] = mutation[3]
        path.unlink()
        np.savez_compressed(path, **arrays)
    return path


@FUZZ
@given(mutation=npz_mutations)
def test_npz_semantic(originals, tmp_path, mutation):
    from mango_data.convert.joint import ConvertOptions, convert

    work = fresh(tmp_path)
    path = apply_npz(originals["npz"], work, mutation)
    out = work / "out"
    result = outcome(convert, path, out, ConvertOptions("2x4"), out=out)
    if mutation[0] in ("header", "zipsize", "number") or mutation[1] in ("fifo", "link-to-fifo", "dangling-link",
                                                                          "directory"):  # fmt: skip
        assert result == "refused", mutation
    else:
        assert json.loads((out / "manifest.json").read_text())["source"][0]["path"] == str(path.resolve())


# ---- ManiSkill / RoboFactory .h5 ----


h5_mutations = st.one_of(
    st.tuples(st.just("fs"), st.sampled_from(["h5", "json"]), st.sampled_from(FS_KINDS)),
    st.tuples(st.just("bomb"), st.sampled_from(["actions/panda-0", "obs/agent/panda-1/qvel", "success",
                                                "obs/sensor_data/head_camera_agent0/rgb"]),
              st.integers(1_000, 10**7)),
    st.tuples(st.just("camera"), st.sampled_from([h for h in HOSTILE if "/" not in h and h not in ("", ".")])),
    st.tuples(st.just("number"), st.sampled_from(["actions/panda-1", "obs/agent/panda-0/qpos"]), st.integers(0, 3),
              st.sampled_from(BAD_NUMBERS)),
    st.tuples(st.just("outside"), st.sampled_from(["external-link", "external-storage", "virtual"])),
)


def apply_h5(src: Path, work: Path, mutation) -> Path:
    path = work / src.name
    shutil.copyfile(src, path)
    shutil.copyfile(src.with_suffix(".json"), path.with_suffix(".json"))
    kind = mutation[0]
    if kind == "fs":
        replace_path(path if mutation[1] == "h5" else path.with_suffix(".json"), mutation[2], work)
        return path
    with h5py.File(path, "r+") as f:
        if kind == "bomb":
            key, rows = f"traj_1/{mutation[1]}", mutation[2]
            old = f[key]
            shape, dtype = (rows, *old.shape[1:]), old.dtype
            del f[key]
            f.create_dataset(key, shape=shape, dtype=dtype)  # declared, never written
        elif kind == "camera":
            for g in ("traj_0", "traj_1"):
                f.move(f"{g}/obs/sensor_data/head_camera_global", f"{g}/obs/sensor_data/{mutation[1]}")
        elif kind == "number":
            key = f"traj_0/{mutation[1]}"
            data = f[key][...].astype(np.float64)
            data[mutation[2], 0] = mutation[3]
            del f[key]
            f[key] = data
        else:
            other = work / "other.h5"
            with h5py.File(other, "w") as o:
                o["x"] = np.arange(10)
            if mutation[1] == "external-link":
                f["traj_0/obs/extra/x"] = h5py.ExternalLink(str(other), "/x")
            elif mutation[1] == "external-storage":
                f.create_dataset("traj_0/obs/extra/x", shape=(10,), dtype="i8", external=[(str(other), 0, 80)])
            else:
                layout = h5py.VirtualLayout(shape=(10,), dtype="i8")
                layout[:] = h5py.VirtualSource(str(other), "x", shape=(10,))
                f.create_virtual_dataset("traj_0/obs/extra/x", layout)
    return path


@FUZZ
@given(mutation=h5_mutations)
def test_h5_semantic(originals, tmp_path, mutation):
    from mango_data.convert.entities import EntityOptions, convert_entities

    work = fresh(tmp_path)
    path = apply_h5(originals["h5"], work, mutation)
    out = work / "out"
    result = outcome(convert_entities, [str(path)], out, EntityOptions(image_size=8, workers=1), out=out)
    if not (mutation[0] == "fs" and mutation[2] == "link-to-copy"):
        assert result == "refused", mutation


# ---- RoboFactory DP zarr ----


zarr_mutations = st.one_of(
    st.tuples(st.just("fs"), st.sampled_from(["data/state/0.0", "data/action/.zarray", "meta/episode_ends/0"]),
              st.sampled_from([*FS_KINDS[:4], "link-out"])),
    st.tuples(st.just("shape"), st.sampled_from(["data/state", "data/action", "data/head_camera"]),
              st.integers(1_000, 10**9)),
    st.tuples(st.just("blosc"), st.sampled_from(["data/state/0.0", "data/head_camera/0.0.0.0", "meta/episode_ends/0"]),
              st.integers(1 << 16, 1 << 31)),
    st.tuples(st.just("number"), st.integers(0, 8), st.sampled_from(BAD_NUMBERS)),
)


def apply_zarr(srcs: list[Path], work: Path, mutation) -> list[Path]:
    copies = []
    for p in srcs:
        shutil.copytree(p, work / p.name)
        copies.append(work / p.name)
    root, kind = copies[0], mutation[0]
    if kind == "fs":
        target = root / mutation[1]
        if mutation[2] == "link-out":
            shutil.copyfile(target, work / "outside")
            target.unlink()
            target.symlink_to(work / "outside")
        else:
            replace_path(target, mutation[2], work)
    elif kind == "shape":
        meta = root / mutation[1] / ".zarray"
        m = json.loads(meta.read_text())
        m["shape"][0] = mutation[2]
        meta.write_text(json.dumps(m))
    elif kind == "blosc":
        chunk = root / mutation[1]
        data = bytearray(chunk.read_bytes())
        struct.pack_into("<I", data, 4, mutation[2])
        chunk.write_bytes(bytes(data))
    else:
        import zarr

        z = zarr.open_group(str(root), mode="r+")["data/state"]
        data = z[...]
        data[mutation[1], 0] = np.float32(mutation[2]) if abs(mutation[2]) < 3e38 else np.float32("inf")
        z[...] = data
    return copies


@FUZZ
@given(mutation=zarr_mutations)
def test_zarr_semantic(originals, tmp_path, mutation):
    from mango_data.convert.entities import EntityOptions, convert_entities

    work = fresh(tmp_path)
    copies = apply_zarr(originals["zarr"], work, mutation)
    out = work / "out"
    result = outcome(convert_entities, [str(c) for c in copies], out, EntityOptions(image_size=8, workers=1), out=out)
    assert result == "refused", mutation


# ---- MCAP: Mango exports and mapped robot logs ----


mcap_mutations = st.one_of(
    st.tuples(st.just("fs"), st.sampled_from(["mcap", "mapping"]), st.sampled_from(FS_KINDS)),
    st.tuples(st.just("camera"), st.sampled_from(HOSTILE)),
    st.tuples(st.just("agent-name"), st.sampled_from(HOSTILE)),
    st.tuples(st.just("chunk"), st.integers(1 << 30, 1 << 50)),
    st.tuples(st.just("number"), st.integers(0, 74), st.sampled_from(BAD_NUMBERS)),
)


def _rewrite(src: Path, dst: Path, manifest=None, message=None) -> None:
    from tests.test_source_safety import rewrite_export

    rewrite_export(src, dst, manifest=manifest, message=message)


def run_mcap(originals: dict, work: Path, mutation) -> tuple[str, Path]:
    from mango_data.convert.entities import EntityOptions, convert_entities
    from mango_data.format.writer import write_arrays
    from mango_data.sources.mango_mcap import read_mango_mcap
    from mango_data.sources.mcap import read_mapped_mcap

    export, log, mapping = work / "ds.mcap", work / "log.mcap", work / "map.toml"
    shutil.copyfile(originals["mcap"], export)
    shutil.copyfile(originals["log"], log)
    shutil.copyfile(originals["mapping"], mapping)
    kind, mapped = mutation[0], mutation[0] == "agent-name" or (mutation[0] == "fs" and mutation[1] == "mapping")
    if kind == "fs":
        replace_path(export if mutation[1] == "mcap" else mapping, mutation[2], work)
    elif kind == "camera":
        _rewrite(originals["mcap"], export, manifest=lambda m: m["params"].__setitem__("global_cameras", [mutation[1]]))
    elif kind == "agent-name":
        mapping.write_text(mapping.read_text().replace('name = "left"', f"name = {json.dumps(mutation[1])}"))
    elif kind == "chunk":
        data = bytearray(export.read_bytes())
        at = 8
        while data[at] != 0x06:
            at += 9 + struct.unpack_from("<Q", data, at + 1)[0]
        struct.pack_into("<Q", data, at + 9 + 16, mutation[1])
        export.write_bytes(bytes(data))
    else:
        row, value = mutation[1], mutation[2]
        seen = [-1]

        def message(topic, payload):
            if topic == "/state":
                seen[0] += 1
                if seen[0] == row:
                    payload["data"][0] = value

        _rewrite(originals["mcap"], export, message=message)
    out = work / "out"

    def imported() -> None:
        if mapped:
            convert_entities(read_mapped_mcap([log], mapping), out, EntityOptions(image_size=0, workers=1))
        else:
            base, arrays, ends = read_mango_mcap(export)
            write_arrays(out, arrays, ends, base)

    return outcome(imported, out=out), out


@FUZZ
@given(mutation=mcap_mutations)
def test_mcap_semantic(originals, tmp_path, mutation):
    work = fresh(tmp_path)
    result, _out = run_mcap(originals, work, mutation)
    assert not (work / "evil").exists() and not Path("/abs").exists()
    if not (mutation[0] == "fs" and mutation[2] == "link-to-copy"):
        assert result == "refused", mutation
