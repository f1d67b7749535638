"""Reading sources safely (issue 15): only regular files are read (a FIFO or device is refused unopened, links are
resolved and recorded), nothing outside the input is read (HDF5 external links, external storage and virtual
datasets are refused), every declared size is checked before memory is allocated (npz headers and zip sizes, HDF5
shapes against stored bytes, DP zarr chunk headers, MCAP chunk sizes, zstd frames inside Mango datasets), names
from files are single path components, and numbers that would not survive the conversion are refused."""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import subprocess
import sys
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest

import mango_data
from mango_data.errors import MangoError
from tests import helpers

ONE_LINE_ERROR = r"^Error: [^\n]+\n$"


@dataclass
class Run:
    returncode: int
    stdout: str
    stderr: str
    rss_kb: int  # the child's peak resident set (ru_maxrss)
    timed_out: bool


def mango(*args, cwd: Path, timeout: float = 120) -> Run:
    """``mango-data ARGS`` as a user runs it, with its peak RSS (``wait4``) and a watchdog: a hang is a failure,
    not a stuck test run."""
    out, err = cwd / ".stdout", cwd / ".stderr"
    with open(out, "w") as o, open(err, "w") as e:
        p = subprocess.Popen([sys.executable, "-m", "mango_data.cli", *map(str, args)], stdout=o, stderr=e,
                             stdin=subprocess.DEVNULL, cwd=cwd, env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip
        fired = threading.Event()

        def kill() -> None:
            fired.set()
            p.kill()

        timer = threading.Timer(timeout, kill)
        timer.start()
        _, status, usage = os.wait4(p.pid, 0)
        timer.cancel()
        p.returncode = os.waitstatus_to_exitcode(status)
    return Run(p.returncode, out.read_text(), err.read_text(), usage.ru_maxrss, fired.is_set())


@pytest.fixture(scope="module")
def baseline_kb(tmp_path_factory) -> int:
    """Peak RSS of ``mango-data --version``: the cost of starting Python and importing Mango."""
    return mango("--version", cwd=tmp_path_factory.mktemp("baseline")).rss_kb


def refused(run: Run, pattern: str) -> None:
    assert not run.timed_out, "hung"
    assert run.returncode == 1, (run.returncode, run.stderr)
    assert "Traceback" not in run.stderr, run.stderr
    import re

    assert re.match(ONE_LINE_ERROR, run.stderr), run.stderr
    assert re.search(pattern, run.stderr), run.stderr


def bounded(run: Run, baseline_kb: int, input_bytes: int, margin_mb: int = 200) -> None:
    """Peak RSS within 2x the input plus a constant (imports of the converter's own modules: a generous margin)
    over the ``--version`` baseline."""
    limit = baseline_kb + 2 * input_bytes // 1024 + margin_mb * 1024
    assert run.rss_kb <= limit, f"peak RSS {run.rss_kb} KB > {limit} KB"


# ---- crafted inputs ----


def npy(arr: np.ndarray, shape: tuple | None = None) -> bytes:
    """An .npy member; ``shape``: the header declares this shape instead (the data stays ``arr``'s)."""
    b = io.BytesIO()
    if shape is None:
        np.lib.format.write_array(b, arr)
    else:
        header = {"descr": np.lib.format.dtype_to_descr(arr.dtype), "fortran_order": False, "shape": shape}
        np.lib.format.write_array_header_1_0(b, header)
        b.write(arr.tobytes())
    return b.getvalue()


def small_arrays(n: int = 100, dtype=np.float32) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    terminals = np.zeros(n, bool)
    terminals[[n // 2 - 1, n - 1]] = True
    return {"observations": rng.normal(size=(n, 29)).astype(dtype), "actions": rng.uniform(-1, 1, (n, 8)).astype(
        np.float32), "terminals": terminals}  # fmt: skip


def write_zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def inflate_zip_size(path: Path, member: str, size: int) -> None:
    """Make the central directory claim ``size`` uncompressed bytes for ``member`` (what a zip bomb declares)."""
    data = bytearray(path.read_bytes())
    name = member.encode()
    at = data.rfind(b"PK\x01\x02")
    while at >= 0:
        n = struct.unpack_from("<H", data, at + 28)[0]
        if data[at + 46 : at + 46 + n] == name:
            struct.pack_into("<I", data, at + 24, size)
            path.write_bytes(bytes(data))
            return
        at = data.rfind(b"PK\x01\x02", 0, at)
    raise AssertionError(member)


def terminals_bomb(path: Path, rows: int = 20_000_000) -> Path:
    """The issue's case: a small file whose ``terminals`` really holds ``rows`` (zeros deflate ~1000:1)."""
    a = small_arrays()
    t = np.zeros(rows, bool)
    t[-1] = True
    np.savez_compressed(path, observations=a["observations"], actions=a["actions"], terminals=t)
    return path


def header_bomb(path: Path, rows: int = 400_000_000) -> Path:
    """``terminals``' npy header declares ``rows`` rows; the member holds 100."""
    a = small_arrays()
    return write_zip(path, {"observations.npy": npy(a["observations"]), "actions.npy": npy(a["actions"]),
                            "terminals.npy": npy(a["terminals"], shape=(rows,))})  # fmt: skip


def zip_size_bomb(path: Path) -> Path:
    """The header and the zip's uncompressed size agree on 2 GB; the compressed member is a few hundred bytes."""
    a = small_arrays()
    rows = 2_000_000_000
    path = write_zip(path, {"observations.npy": npy(a["observations"]), "actions.npy": npy(a["actions"]),
                            "terminals.npy": npy(a["terminals"], shape=(rows,))})  # fmt: skip
    inflate_zip_size(path, "terminals.npy", rows + 128)
    return path


def h5_source(tmp_path: Path, name: str = "LiftBarrier-rf.h5") -> Path:
    return helpers.maniskill_h5(tmp_path / name, [4, 5])


# ---- 1. only regular files are read ----


def _fifo_cases(tmp_path: Path) -> list[tuple[list, str]]:
    npz = tmp_path / "fifo.npz"
    os.mkfifo(npz)
    h5 = tmp_path / "fifo.h5"
    os.mkfifo(h5)
    sidecar = h5_source(tmp_path / "side")
    sidecar.with_suffix(".json").unlink()
    os.mkfifo(sidecar.with_suffix(".json"))
    mcap = tmp_path / "fifo.mcap"
    os.mkfifo(mcap)
    log = helpers.robot_log_mcap(tmp_path / "log.mcap")
    mapping = tmp_path / "map.toml"
    os.mkfifo(mapping)
    zarrs = helpers.robofactory_zarr(tmp_path / "zarr", [4, 5])
    chunk = zarrs[0] / "data" / "state" / "0.0"
    chunk.unlink()
    os.mkfifo(chunk)
    link = tmp_path / "link.npz"
    link.symlink_to(npz)
    return [
        ([npz, "-f", "2x4"], r"fifo\.npz: is not a regular file \(a FIFO\)"),
        ([link, "-f", "2x4"], r"link\.npz: is not a regular file \(a FIFO\)"),
        ([h5], r"fifo\.h5: is not a regular file \(a FIFO\)"),
        ([sidecar], r"LiftBarrier-rf\.json: is not a regular file \(a FIFO\)"),
        ([mcap], r"fifo\.mcap: is not a regular file \(a FIFO\)"),
        ([log, "--mapping", mapping], r"map\.toml: is not a regular file \(a FIFO\)"),
        ([*zarrs], r"0\.0: is not a regular file \(a FIFO\); refusing to read it as part of zarr store"),
    ]


def test_fifos_are_refused_without_being_opened(tmp_path):
    """A FIFO would block the reader forever (nobody writes to it): each is refused in one line, quickly."""
    for args, pattern in _fifo_cases(tmp_path):
        out = tmp_path / "out"
        run = mango("convert", *args, "--out", out, cwd=tmp_path, timeout=60)
        refused(run, pattern)
        assert not out.exists()


def test_devices_and_dangling_links_are_refused(tmp_path):
    from mango_data.sources import load_source

    dangling = tmp_path / "gone.npz"
    dangling.symlink_to(tmp_path / "nowhere.npz")
    with pytest.raises(MangoError, match=r"gone\.npz: no such file"):
        load_source(dangling)
    if os.path.exists("/dev/zero"):
        device = tmp_path / "zero.npz"
        device.symlink_to("/dev/zero")
        with pytest.raises(MangoError, match=r"zero\.npz: is not a regular file \(a device\)"):
            load_source(device)


def test_a_symlinked_source_is_recorded_by_its_name_and_bytes_not_its_path(tmp_path):
    """A source is recorded by the name it was given, its size and sha256 (of the file the link resolves to), never
    by a path: the same bytes elsewhere give the same manifest."""
    import hashlib

    from mango_data.convert.entities import EntityOptions, convert_entities
    from mango_data.convert.joint import ConvertOptions, convert

    real = helpers.uneven_episodes(tmp_path / "real" / "antmaze-medium-navigate-v0.npz", [10, 12])
    link = tmp_path / "antmaze-medium-navigate-v0.npz"
    link.symlink_to(real)
    m = convert(link, tmp_path / "ds", ConvertOptions("2x4"))
    data = real.read_bytes()
    expected = {"name": link.name, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
                "format": "ogbench-npz"}  # fmt: skip
    assert m["source"] == [expected]
    assert json.loads((tmp_path / "ds" / "manifest.json").read_text())["source"] == [expected]
    h5 = h5_source(tmp_path / "h5real")
    (tmp_path / "h5").mkdir()
    for suffix in (".h5", ".json"):
        (tmp_path / "h5" / f"LiftBarrier-rf{suffix}").symlink_to(h5.with_suffix(suffix))
    m = convert_entities([str(tmp_path / "h5" / "LiftBarrier-rf.h5")], tmp_path / "ds2",
                         EntityOptions(image_size=8, workers=1))  # fmt: skip
    assert [s["name"] for s in m["source"]] == ["LiftBarrier-rf.h5", "LiftBarrier-rf.json"]
    assert [s["sha256"] for s in m["source"]] == [hashlib.sha256(p.read_bytes()).hexdigest()
                                                  for p in (h5, h5.with_suffix(".json"))]  # fmt: skip
    assert not any("path" in s for s in m["source"])
    assert str(tmp_path) not in (tmp_path / "ds2" / "manifest.json").read_text()


# ---- 2. HDF5 never makes Mango read other files ----


def _external_link(f: h5py.File, other: Path) -> str:
    f["traj_0/obs/extra/elsewhere"] = h5py.ExternalLink(str(other), "/x")
    return "/traj_0/obs/extra/elsewhere"


def _external_storage(f: h5py.File, other: Path) -> str:
    f["traj_1"].create_dataset("obs/extra/raw", shape=(10,), dtype="i8", external=[(str(other), 0, 80)])
    return "/traj_1/obs/extra/raw"


def _virtual(f: h5py.File, other: Path) -> str:
    layout = h5py.VirtualLayout(shape=(10,), dtype="i8")
    layout[:] = h5py.VirtualSource(str(other), "x", shape=(10,))
    f["traj_0/obs/extra"].create_virtual_dataset("mapped", layout)
    return "/traj_0/obs/extra/mapped"


@pytest.mark.parametrize("make,pattern", [
    (_external_link, r"is an external link to .*other\.h5:/x; refusing to read other files"),
    (_external_storage, r"keeps its data in external file .*other\.h5'; refusing to read other files"),
    (_virtual, r"is a virtual dataset \(it maps other files\); refusing to read other files"),
])  # fmt: skip
def test_hdf5_that_reads_other_files_is_refused(tmp_path, make, pattern):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = np.arange(10)
    src = h5_source(tmp_path)
    with h5py.File(src, "r+") as f:
        where = make(f, other)
    run = mango("convert", src, "--out", tmp_path / "out", cwd=tmp_path)
    refused(run, rf"LiftBarrier-rf\.h5: '{where}' " + pattern)
    assert not (tmp_path / "out").exists()


def test_hdf5_declared_size_bomb(tmp_path, baseline_kb):
    """An unwritten dataset reads as fill values: 6 GB declared in a file of kilobytes is refused unread."""
    src = h5_source(tmp_path)
    with h5py.File(src, "r+") as f:
        del f["traj_0/obs/sensor_data/head_camera_global/rgb"]
        f["traj_0"].create_dataset("obs/sensor_data/head_camera_global/rgb", shape=(5, 20_000, 20_000, 3), dtype="u1",
                                   chunks=(1, 256, 256, 3), compression="gzip")  # fmt: skip
    run = mango("convert", src, "--out", tmp_path / "out", cwd=tmp_path)
    refused(run, r"traj_0: 'obs/sensor_data/head_camera_global/rgb' declares shape \(5, 20000, 20000, 3\) uint8 "
                 r"\(6,000,000,000 bytes\) but stores 0 bytes compressed; refusing to allocate it")  # fmt: skip
    bounded(run, baseline_kb, src.stat().st_size)


def test_hdf5_shapes_are_cross_checked_before_reading(tmp_path):
    from mango_data.sources.maniskill import load_h5

    src = h5_source(tmp_path)
    with h5py.File(src, "r+") as f:
        del f["traj_1/obs/sensor_data/head_camera_global/rgb"]
        f["traj_1"].create_dataset("obs/sensor_data/head_camera_global/rgb", shape=(9, 24, 32, 3), dtype="u1")
    with pytest.raises(MangoError, match=r"traj_1: 'obs/sensor_data/head_camera_global/rgb' is uint8 \(9, 24, 32, 3\); "
                                         r"expected uint8 \(6, H, W, 3\)"):  # fmt: skip
        load_h5(src)


def test_gzip_chunks_inflate_to_one_chunk_at_most(tmp_path):
    """Mango's own gzip path (outside HDF5) stops at a chunk's size: a chunk whose stream holds more is refused."""
    import zlib

    from mango_data.sources.maniskill import decode_gzip_chunks

    path = tmp_path / "g.h5"
    with h5py.File(path, "w") as f:
        f.create_dataset("x", data=np.zeros((4, 8), np.uint8), chunks=(4, 8), compression="gzip")
    with h5py.File(path, "r+") as f:
        f["x"].id.write_direct_chunk((0, 0), zlib.compress(bytes(1 << 20)))  # 1 MiB in a 32-byte chunk
    with h5py.File(path, "r") as f, pytest.raises(zlib.error, match="does not inflate to exactly 32 bytes"):
        decode_gzip_chunks(f["x"])


# ---- 3. bounded memory: npz ----


@pytest.mark.parametrize("make,pattern", [
    (terminals_bomb, r"length mismatch: 'observations' has 100 rows but 'terminals' has 20000000"),
    (header_bomb, r"'terminals' declares shape \(400000000,\) bool \(400,000,000 bytes\), but the member holds "
                  r"100 bytes of data"),
    (zip_size_bomb, r"'terminals' declares 2,000,000,128 bytes uncompressed, more than its \d+ compressed bytes can "
                    r"hold \(a zip bomb"),
])  # fmt: skip
def test_npz_size_bombs_are_refused_in_bounded_memory(tmp_path, baseline_kb, make, pattern):
    src = make(tmp_path / "antmaze-medium-navigate-v0.npz")
    run = mango("convert", src, "-f", "2x4", "--out", tmp_path / "out", cwd=tmp_path)
    refused(run, pattern)
    bounded(run, baseline_kb, src.stat().st_size, margin_mb=100)
    assert not (tmp_path / "out").exists()


def test_npz_members_are_cross_checked(tmp_path):
    from mango_data.sources import load_source

    a = small_arrays()
    qpos = np.zeros((99, 15), np.float32)
    src = write_zip(tmp_path / "x.npz", {f"{k}.npy": npy(v) for k, v in a.items()} | {"qpos.npy": npy(qpos)})
    with pytest.raises(MangoError, match=r"length mismatch: 'observations' has 100 rows but 'qpos' has 99"):
        load_source(src)
    src = write_zip(tmp_path / "y.npz", {f"{k}.npy": npy(v) for k, v in a.items()} | {
        "observations.npy": npy(a["observations"].astype(object))})  # fmt: skip
    with pytest.raises(MangoError, match=r"'observations' holds Python objects"):
        load_source(src)
    with zipfile.ZipFile(tmp_path / "z.npz", "w", zipfile.ZIP_BZIP2) as z:
        for k, v in a.items():
            z.writestr(f"{k}.npy", npy(v))
    with pytest.raises(MangoError, match=r"'\w+' is compressed with zip method 12"):
        load_source(tmp_path / "z.npz")


# ---- 7. numbers that would not survive the conversion ----


@pytest.mark.parametrize("value,pattern", [
    (1e39, r"'observations' holds 1e\+39 at row 7, beyond float32's range"),
    (-np.inf, r"'observations' holds NaN or inf \(first at row 7\)"),
    (np.nan, r"'observations' holds NaN or inf \(first at row 7\)"),
])  # fmt: skip
def test_non_finite_and_float32_overflow_are_refused(tmp_path, value, pattern):
    a = small_arrays(dtype=np.float64)
    a["observations"][7, 3] = value
    src = helpers.write_npz(tmp_path / "antmaze-medium-navigate-v0.npz", **a)
    refused(mango("convert", src, "-f", "2x4", "--out", tmp_path / "out", cwd=tmp_path), pattern)


def test_hdf5_float64_actions_beyond_float32_are_refused(tmp_path):
    from mango_data.sources.maniskill import load_h5

    src = h5_source(tmp_path)
    with h5py.File(src, "r+") as f:
        f["traj_1/actions/panda-1"][2, 0] = -3e300
    with pytest.raises(MangoError, match=r"traj_1: 'actions/panda-1' holds -3e\+300 at row 2, beyond float32's range"):
        load_h5(src)


# ---- 4. zstd chunks inside Mango datasets ----


def zstd_bomb(size: int = 512 << 20, content_size: bool = True) -> bytes:
    """A zstd frame of ``size`` zero bytes: ~16 KB."""
    import zstandard

    buf = io.BytesIO()
    c = zstandard.ZstdCompressor(level=1, write_content_size=content_size)
    with c.stream_writer(buf, size=size if content_size else -1, closefd=False) as w:
        piece = min(size, 1 << 20)
        zeros = bytes(piece)
        for _ in range(size // piece):
            w.write(zeros)
    return buf.getvalue()


def plant_chunk(ds: Path, name: str, frame: bytes, monkeypatch) -> None:
    """Rewrite the first shard's ``name`` through zarr, its first inner chunk encoded as ``frame``."""
    import zarr

    from mango_data.format.codecs import BoundedZstdCodec

    shard = ds / "shards" / "shard-00000.zarr"
    z = zarr.open_group(str(shard), mode="r+")[name]
    data = z[...]
    original = BoundedZstdCodec._encode_sync
    done = []

    def encode(self, chunk_bytes, chunk_spec):
        if not done:
            done.append(True)
            return chunk_spec.prototype.buffer.from_bytes(frame)
        return original(self, chunk_bytes, chunk_spec)

    monkeypatch.setattr(BoundedZstdCodec, "_encode_sync", encode)
    z[...] = data
    monkeypatch.setattr(BoundedZstdCodec, "_encode_sync", original)


@pytest.fixture
def small_dataset(tmp_path):
    from mango_data.convert.joint import ConvertOptions, convert

    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [20, 30])
    convert(src, tmp_path / "ds", ConvertOptions("2x4"))
    return tmp_path / "ds"


def test_a_zstd_bomb_chunk_is_refused_by_validate(small_dataset, tmp_path, baseline_kb, monkeypatch):
    bomb = zstd_bomb()
    assert len(bomb) < 64 << 10
    plant_chunk(small_dataset, "data/goal_index", bomb, monkeypatch)  # a zstd-compressed array (int64)
    run = mango("validate", small_dataset, cwd=tmp_path)
    assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr
    lines = run.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("invalid: "), run.stderr
    assert "shard-00000.zarr/data/goal_index" in lines[0]
    assert "declares 536,870,912 bytes, more than the" in lines[0]
    bounded(run, baseline_kb, 0, margin_mb=150)
    decoded = r"shard-00000\.zarr/data/goal_index: cannot be decoded .*declares 536,870,912"
    with pytest.raises(MangoError, match=decoded):
        mango_data.open(str(small_dataset)).array("data/goal_index")


@pytest.mark.parametrize("frame,pattern", [
    (lambda: zstd_bomb(8 << 20, content_size=False), "does not declare its size"),
    (lambda: zstd_bomb(64) + zstd_bomb(64), "bytes follow the zstd frame"),  # a first frame within the chunk
    (lambda: b"\x50\x2a\x4d\x18" + bytes(12), "skippable frame"),
])  # fmt: skip
def test_zstd_frames_that_cannot_be_bounded_are_refused(small_dataset, monkeypatch, frame, pattern):
    plant_chunk(small_dataset, "data/reward", frame(), monkeypatch)
    problems = mango_data.validate(str(small_dataset)).problems
    assert problems and all("\n" not in p for p in problems)
    assert any("data/reward" in p and pattern in p for p in problems), problems


def test_bounded_codec_writes_what_zarr_writes(small_dataset):
    import zarr

    from mango_data.format.codecs import BoundedZstdCodec

    meta = json.loads((small_dataset / "shards" / "shard-00000.zarr" / "data" / "goal_index" / "zarr.json").read_text())
    inner = meta["codecs"][0]["configuration"]["codecs"]
    assert {"name": "zstd", "configuration": {"level": -1, "checksum": True}} in inner
    assert zarr.config.get("codecs.zstd") == "mango_data.format.codecs.BoundedZstdCodec"
    assert BoundedZstdCodec(level=1, checksum=True).to_dict() == {"name": "zstd",
                                                                  "configuration": {"level": 1, "checksum": True}}
    assert mango_data.validate(str(small_dataset)).ok


def test_a_flipped_byte_in_a_checksummed_float_chunk_is_refused(small_dataset, tmp_path):
    """Float arrays are stored uncompressed behind a CRC-32C (``spec.array_compressors``): a flipped byte in one is
    caught by its chunk's checksum, in validate and in every read."""
    meta = json.loads((small_dataset / "shards" / "shard-00000.zarr" / "data" / "state" / "zarr.json").read_text())
    assert [c["name"] for c in meta["codecs"][0]["configuration"]["codecs"]] == ["bytes", "crc32c"]
    chunk = next(p for p in (small_dataset / "shards" / "shard-00000.zarr" / "data" / "state").rglob("*")
                 if p.is_file() and p.name != "zarr.json")  # fmt: skip
    raw = bytearray(chunk.read_bytes())
    raw[100] ^= 0x01  # inside the first chunk's float bytes: the file decodes to other numbers of the same shape
    chunk.write_bytes(bytes(raw))
    run = mango("validate", small_dataset, cwd=tmp_path)
    assert run.returncode == 1 and "Traceback" not in run.stderr, run.stderr
    lines = run.stderr.splitlines()
    assert len(lines) == 1 and "shard-00000.zarr/data/state" in lines[0], run.stderr
    with pytest.raises(MangoError, match=r"shard-00000\.zarr/data/state: "):
        mango_data.open(str(small_dataset)).array("data/state")


# ---- RoboFactory's DP zarr ----


def test_dp_zarr_reads_nothing_outside_the_store(tmp_path):
    from mango_data.sources import load_entity_source

    zarrs = helpers.robofactory_zarr(tmp_path, [4, 5])
    outside = tmp_path / "outside"
    shutil.copyfile(zarrs[0] / "data" / "state" / "0.0", outside)
    (zarrs[0] / "data" / "state" / "0.0").unlink()
    (zarrs[0] / "data" / "state" / "0.0").symlink_to(outside)
    with pytest.raises(MangoError, match=r"'data/state/0\.0' is a symbolic link out of the store"):
        load_entity_source(zarrs)


def _blosc_lie(zarrs: list[Path]) -> None:
    chunk = zarrs[0] / "data" / "action" / "0.0"
    data = bytearray(chunk.read_bytes())
    struct.pack_into("<I", data, 4, 1 << 30)
    chunk.write_bytes(bytes(data))


def _shape_lie(zarrs: list[Path]) -> None:
    for key in ("state", "action", "head_camera"):
        meta = zarrs[0] / "data" / key / ".zarray"
        m = json.loads(meta.read_text())
        m["shape"][0] = 100_000_000
        meta.write_text(json.dumps(m))


@pytest.mark.parametrize("edit,pattern", [
    (_blosc_lie, r"'data/action' chunk 0\.0: its \d+ bytes do not declare one chunk of 3,200 bytes \(blosc\)"),
    (_shape_lie, r"'data/state' declares shape \(100000000, 8\) \(3,200,000,000 bytes\) but only 1 of its "
                 r"1,000,000 chunks exist \(chunk 1\.0 is missing\)"),
])  # fmt: skip
def test_dp_zarr_declared_sizes_are_checked_first(tmp_path, baseline_kb, edit, pattern):
    zarrs = helpers.robofactory_zarr(tmp_path, [4, 5])
    edit(zarrs)
    run = mango("convert", *zarrs, "--out", tmp_path / "out", cwd=tmp_path)
    refused(run, pattern)
    bounded(run, baseline_kb, 0)


# ---- 5. names from files are single path components ----


def test_hostile_camera_names_are_refused(tmp_path):
    src = h5_source(tmp_path)
    with h5py.File(src, "r+") as f:
        for g in ("traj_0", "traj_1"):
            f.move(f"{g}/obs/sensor_data/head_camera_global", f"{g}/obs/sensor_data/..")
    run = mango("convert", src, "--out", tmp_path / "out", cwd=tmp_path)
    refused(run, r"traj_0 obs/sensor_data: camera name '\.\.' must be a single name")


def test_hostile_mapping_names_are_refused(tmp_path):
    log = helpers.robot_log_mcap(tmp_path / "log.mcap")
    mapping = tmp_path / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="topic").replace('name = "left"', 'name = "/../x"'))
    refused(mango("convert", log, "--mapping", mapping, "--out", tmp_path / "out", cwd=tmp_path),
            r"map\.toml: agents\[0\]\.name: agent name '/\.\./x' must be a single name")  # fmt: skip


# ---- 6. JSON and TOML limits ----


def test_deep_json_sidecar_and_huge_mapping_are_refused(tmp_path):
    src = h5_source(tmp_path)
    src.with_suffix(".json").write_text("[" * 100 + "]" * 100)
    refused(mango("convert", src, "--out", tmp_path / "out", cwd=tmp_path),
            r"LiftBarrier-rf\.json: nested more than 64 levels deep")  # fmt: skip
    log = helpers.robot_log_mcap(tmp_path / "log.mcap")
    mapping = tmp_path / "map.toml"
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="topic") + "#" * (1 << 20) + "\n")
    refused(mango("convert", log, "--mapping", mapping, "--out", tmp_path / "out", cwd=tmp_path),
            r"map\.toml: [\d,]+ bytes, more than the 1,048,576 a MCAP mapping may have")  # fmt: skip
    mapping.write_text(helpers.ROBOT_MAPPING.format(by="topic").replace("rate = 10.0", "rate = 1e12"))
    refused(mango("convert", log, "--mapping", mapping, "--out", tmp_path / "out", cwd=tmp_path),
            r"'rate' \(Hz of the common clock\): must be in \(0, 1e\+06\]")  # fmt: skip


# ---- MCAP: chunks and tampered exports ----


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    from mango_data.convert.entities import EntityOptions, convert_entities
    from mango_data.curation.export import export_mcap

    root = tmp_path_factory.mktemp("export")
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [4, 5])
    convert_entities([str(src)], root / "ds", EntityOptions(image_size=8, workers=1))
    export_mcap(mango_data.open(str(root / "ds")), root / "ds.mcap")
    return root / "ds.mcap"


def rewrite_export(src: Path, dst: Path, manifest=None, message=None) -> Path:
    """A copy of a Mango export with its embedded manifest passed through ``manifest(m)`` and each message's
    payload through ``message(topic, payload)`` (both edit in place)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        records = list(reader.iter_messages(log_time_order=True))
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        schemas, channels = {}, {}
        for schema, channel, msg in records:
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            if channel.message_encoding == "json":
                payload = json.loads(msg.data)
            else:  # the images: foxglove.RawImage, protobuf
                from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

                payload = RawImage.FromString(msg.data)
            if message is not None:
                message(channel.topic, payload)
            data = json.dumps(payload).encode() if isinstance(payload, dict) else payload.SerializeToString()
            w.add_message(channels[channel.id], log_time=msg.log_time, data=data, publish_time=msg.publish_time)
        m = json.loads(meta["mango"]["manifest"])
        if manifest is not None:
            manifest(m)
        w.add_metadata("mango", {**meta["mango"], "manifest": json.dumps(m)})
        w.finish()
    return dst


def _row(topic: str, index: int, edit):
    seen = {}

    def message(t, payload):
        if t == topic:
            seen[t] = seen.get(t, -1) + 1
            if seen[t] == index:
                edit(payload)
    return message


TAMPERINGS = {
    "state NaN": ({}, {"message": _row("/state", 3, lambda p: p["data"].__setitem__(0, float("nan")))}),
    "state 1e39": ({}, {"message": _row("/state", 3, lambda p: p["data"].__setitem__(0, 1e39))}),
    "state ragged": ({}, {"message": _row("/state", 3, lambda p: p["data"].append(1.0))}),
    "goal_index out of range": ({}, {"message": _row("/episode", 2, lambda p: p.__setitem__("goal_index", 10**6))}),
    "valid flipped": ({}, {"message": _row("/episode", 2, lambda p: p.__setitem__("valid", False))}),
    "valid not a bool": ({}, {"message": _row("/episode", 2, lambda p: p.__setitem__("valid", 3))}),
    "episodes backwards": ({}, {"message": _row("/episode", 6, lambda p: p.__setitem__("episode", 0))}),
    "image bytes": ({}, {"message": _row("/agent_0/image", 1, lambda p: setattr(p, "data", b"!!"))}),
    "kind": ({"manifest": lambda m: m.__setitem__("kind", "other")}, {}),
    "columns beyond": ({"manifest": lambda m: m["agents"][0]["obs_columns"].append(999)}, {}),
    "columns shuffled": ({"manifest": lambda m: m["agents"].reverse()}, {}),
    "reward kind": ({"manifest": lambda m: m["params"]["reward"].__setitem__("kind", "bogus")}, {}),
    "reward hit inf": ({"manifest": lambda m: m["params"]["reward"].__setitem__("hit", 1e300)}, {}),
    "reward columns": ({"manifest": lambda m: m["params"]["reward"].__setitem__("columns", [10**6])}, {}),
    "arrays": ({"manifest": lambda m: m["arrays"].pop()}, {}),
    "camera escapes": ({"manifest": lambda m: m["params"].__setitem__("global_cameras", ["../../evil"])}, {}),
    "dataset not names": ({"manifest": lambda m: m.__setitem__("dataset", {"name": [1, 2]})}, {}),
    "name": ({"manifest": lambda m: m.__setitem__("name", 7)}, {}),
}


@pytest.mark.parametrize("case", sorted(TAMPERINGS))
def test_a_tampered_export_never_writes_an_invalid_dataset(export, tmp_path, case):
    """Refused in one line before anything is written, or (for edits that change nothing ``validate`` checks)
    imported into a dataset that validates."""
    from mango_data.format.writer import write_arrays
    from mango_data.sources.mango_mcap import read_mango_mcap

    a, b = TAMPERINGS[case]
    src = rewrite_export(export, tmp_path / "t.mcap", **a, **b)
    out = tmp_path / "out"
    try:
        base, arrays, ends = read_mango_mcap(src)
    except MangoError as exc:
        assert "\n" not in str(exc)
        assert not out.exists()
        return
    write_arrays(out, arrays, ends, base)
    assert mango_data.validate(str(out)).ok, (case, mango_data.validate(str(out)).problems)


JOINT_TAMPERINGS = {
    "agents swapped": lambda m: m["agents"].reverse(),
    "factorization": lambda m: m["params"].__setitem__("factorization", "9x9"),
    "columns beyond": lambda m: m["agents"][1]["obs_columns"].append(29),
    "recipe": lambda m: m.__setitem__("recipe", ["x"]),
}


@pytest.mark.parametrize("case", sorted(JOINT_TAMPERINGS))
def test_a_tampered_joint_control_export_is_refused(small_dataset, tmp_path, case):
    from mango_data.curation.export import export_mcap
    from mango_data.sources.mango_mcap import read_mango_mcap

    export_mcap(mango_data.open(str(small_dataset)), tmp_path / "a.mcap")
    src = rewrite_export(tmp_path / "a.mcap", tmp_path / "t.mcap", manifest=JOINT_TAMPERINGS[case])
    with pytest.raises(MangoError, match=r"t\.mcap: [^\n]+$"):
        read_mango_mcap(src)


def test_the_camera_that_escapes_is_refused_by_name(export, tmp_path):
    src = rewrite_export(export, tmp_path / "t.mcap", **TAMPERINGS["camera escapes"][0])
    refused(mango("convert", src, "--out", tmp_path / "out", cwd=tmp_path),
            r"params\.global_cameras: camera name '\.\./\.\./evil' must be a single name")  # fmt: skip
    assert not (tmp_path / "evil").exists() and not (tmp_path / "out").exists()


def test_an_mcap_chunk_declaring_more_than_it_holds_is_refused(export, tmp_path, baseline_kb):
    data = bytearray(export.read_bytes())
    at = 8  # after the magic: walk the records (opcode, length) to the first chunk
    while data[at] != 0x06:
        at += 9 + struct.unpack_from("<Q", data, at + 1)[0]
    struct.pack_into("<Q", data, at + 9 + 16, 1 << 36)  # its uncompressed size: 64 GiB
    bomb = tmp_path / "bomb.mcap"
    bomb.write_bytes(bytes(data))
    run = mango("convert", bomb, "--out", tmp_path / "out", cwd=tmp_path)
    refused(run, r"the chunk at byte [\d,]+ declares 68,719,476,736 bytes uncompressed from [\d,]+ zstd bytes; "
                 r"refusing to inflate it")  # fmt: skip
    bounded(run, baseline_kb, bomb.stat().st_size)
