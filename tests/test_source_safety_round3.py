"""Reading sources safely, round 3 (issue 32, items 1, 4 and 5): every declared size is checked against the bytes
present before anything is allocated (``mango_data.sizes``), names that arrive inside foreign data go through the
one name checker (``files.component``), ``--start-time`` keeps nanoseconds, unusual but legal data converts, and
the libraries' own exceptions become one line at each reader's edge. Everything runs through the CLI as a user runs
it: one ``Error:`` line naming the input, no traceback, the child's peak RSS (``wait4``) bounded, and every file
outside the output byte for byte as it was."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

import mango_data
from tests import helpers
from tests.test_source_safety import ONE_LINE_ERROR, mango
from tests.test_source_safety_round2 import snapshot

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

NS = 1_000_000_000
BOMB_ROWS = 20_000_000  # rows a size-lying file declares: 20M rows of the read columns are 0.7-0.9 GB
RSS_MARGIN_MB = 150  # peak RSS a refusal may take over `mango-data --version` (pyarrow's and zarr's imports)


@pytest.fixture(scope="module")
def baseline_kb(tmp_path_factory) -> int:
    """Peak RSS of ``mango-data --version``: the cost of starting Python and importing Mango."""
    return mango("--version", cwd=tmp_path_factory.mktemp("baseline")).rss_kb


def refuses(root: Path, args: list, says: str, *, out: Path | None = None, baseline_kb: int | None = None) -> str:
    """``mango-data ARGS`` fails with exit 1 and one ``Error:`` line holding ``says``, no traceback, no output, no
    file under ``root`` (the inputs and their neighbours) changed, and (``baseline_kb`` given) a peak RSS within
    ``RSS_MARGIN_MB`` of the baseline."""
    before = snapshot(root)
    cwd = root.parent / f"{root.name}.cwd"
    cwd.mkdir(exist_ok=True)
    run = mango(*args, cwd=cwd)
    assert not run.timed_out, "hung"
    assert run.returncode == 1, (run.returncode, run.stderr)
    assert "Traceback" not in run.stderr + run.stdout, run.stderr
    assert re.match(ONE_LINE_ERROR, run.stderr), run.stderr
    assert says in run.stderr, run.stderr
    if out is not None:
        assert not out.exists()
    if baseline_kb is not None:
        print(f"peak RSS {run.rss_kb / 1024:.1f} MB (baseline {baseline_kb / 1024:.1f} MB): {run.stderr.strip()}")
        assert run.rss_kb < baseline_kb + RSS_MARGIN_MB * 1024, f"peak RSS {run.rss_kb} KB"
    assert snapshot(root) == before, "a file outside the output changed"
    return run.stderr


# ---- declared sizes: checked against the bytes present before anything is allocated ----


def _set(table, column: str, values):
    return table.set_column(table.schema.get_field_index(column), column, values)


def lerobot_rows_bomb(root: Path, rows: int = BOMB_ROWS) -> Path:
    """A LeRobot v3 directory (``helpers.lerobot_dir``'s layout) whose data file, episodes and info.json all agree on
    one episode of ``rows`` frames, written by pyarrow as constant columns: a parquet file of a few hundred KB whose
    footer declares ``rows`` rows (the issue's case: 134M rows in 52 KB). The columns are zeros (calloc'd pages, so
    writing it costs this process little), and ``index`` is no ``arange``: Mango read it all to find that out."""
    helpers.lerobot_dir(root, [6, 8, 5])
    f32, i64 = pa.array(np.zeros(rows, np.float32)), pa.array(np.zeros(rows, np.int64))
    table = pa.table({"observation.state": f32, "action": f32, "timestamp": f32, "frame_index": i64,
                      "episode_index": i64, "index": i64, "task_index": i64})  # fmt: skip
    pq.write_table(table, root / "data/chunk-000/file-000.parquet", row_group_size=rows, compression="zstd")
    episodes = root / "meta/episodes/chunk-000/file-000.parquet"
    e = pq.read_table(episodes).slice(0, 1)
    e = _set(_set(e, "length", pa.array([rows], pa.int64())), "dataset_to_index", pa.array([rows], pa.int64()))
    pq.write_table(e, episodes)
    info = json.loads((root / "meta/info.json").read_text())
    info["total_frames"], info["total_episodes"] = rows, 1
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))
    return root


def test_a_lerobot_data_file_declaring_more_rows_than_its_bytes_hold_is_refused(tmp_path, baseline_kb):
    src = lerobot_rows_bomb(tmp_path / "in" / "lr")
    data = src / "data/chunk-000/file-000.parquet"
    assert pq.read_metadata(data).num_rows == BOMB_ROWS and data.stat().st_size < 1 << 20
    refuses(tmp_path / "in", ["convert", src, "--out", tmp_path / "ds"],
            f"lr/data/chunk-000/file-000.parquet: 20,000,000 rows of 'index', 'episode_index', 'frame_index', "
            f"'observation.state', 'action' declares 960,000,000 bytes, more than its {data.stat().st_size:,} bytes "
            "can hold (1032:1, deflate's ceiling); refusing to allocate them", out=tmp_path / "ds",
            baseline_kb=baseline_kb)  # fmt: skip


def test_a_lerobot_episodes_file_declaring_more_rows_than_its_bytes_hold_is_refused(tmp_path, baseline_kb):
    src = tmp_path / "in" / "lr"
    helpers.lerobot_dir(src, [6, 8, 5])
    episodes = src / "meta/episodes/chunk-000/file-000.parquet"
    zeros = pa.array(np.zeros(BOMB_ROWS, np.int64))
    pq.write_table(pa.table({c: zeros for c in ("episode_index", "length", "dataset_from_index", "dataset_to_index",
                                                "data/chunk_index", "data/file_index")}),
                   episodes, row_group_size=BOMB_ROWS, compression="zstd")  # fmt: skip
    refuses(tmp_path / "in", ["convert", src, "--out", tmp_path / "ds"],
            "lr/meta/episodes/chunk-000/file-000.parquet: 20,000,000 rows of 'episode_index', 'length', "
            "'dataset_from_index', 'dataset_to_index', 'data/chunk_index', 'data/file_index' declares 960,000,000 "
            "bytes", out=tmp_path / "ds", baseline_kb=baseline_kb)  # fmt: skip


def test_a_dp_zarr_array_whose_chunks_are_honest_but_whose_whole_is_a_bomb_is_refused(tmp_path, baseline_kb):
    """Blosc's zstd turns 32 MB of ones into ~8 KB, each chunk's header saying its 32 MB honestly: the array, 10M
    rows of 8 float32 over ten such chunks, is 320 MB from 80 KB, beyond deflate's ratio."""
    import zarr
    from numcodecs import Blosc

    root = tmp_path / "in"
    zarrs = helpers.robofactory_zarr(root, [4, 5])
    g = zarr.open_group(str(zarrs[0]), mode="a", zarr_format=2)
    del g["data/state"]
    big = g.create_array("data/state", shape=(10_000_000, 8), dtype="float32", chunks=(1_000_000, 8),
                         compressors=Blosc(cname="zstd", clevel=3, shuffle=1))  # fmt: skip
    ones = np.ones((1_000_000, 8), np.float32)  # not the fill value, so zarr writes every chunk
    for i in range(10):
        big[i * 1_000_000:(i + 1) * 1_000_000] = ones
    stored = sum(p.stat().st_size for p in (zarrs[0] / "data/state").iterdir() if not p.name.startswith("."))
    refuses(root, ["convert", *zarrs, "--out", tmp_path / "ds"],
            f"LiftBarrier-rf_Agent0_2.zarr: 'data/state' of shape (10000000, 8) declares 320,000,000 bytes, more "
            f"than its {stored:,} bytes can hold (1032:1, deflate's ceiling)", out=tmp_path / "ds",
            baseline_kb=baseline_kb)  # fmt: skip


# ---- --start-time keeps nanoseconds ----


def test_an_iso_start_time_keeps_its_nanoseconds(tmp_path):
    from mcap.reader import make_reader

    from mango_data.convert.entities import EntityOptions, convert_entities

    src = helpers.maniskill_h5(tmp_path / "src" / "LiftBarrier-rf.h5", [4, 3])
    convert_entities([str(src)], tmp_path / "ds", EntityOptions(image_size=8, workers=1))
    t0 = 1767323045 * NS + 123_456_789
    logs = {}
    for form in ("2026-01-02T03:04:05.123456789Z", "2026-01-02T04:04:05,123456789+01:00", "1767323045.123456789"):
        out = tmp_path / f"{len(logs)}.mcap"
        run = mango("export", tmp_path / "ds", "--format", "mcap", "--out", out, "--start-time", form, "--rate", 4,
                    cwd=tmp_path)  # fmt: skip
        assert run.returncode == 0, run.stderr
        with open(out, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: m.metadata for m in reader.iter_metadata()}["mango"]
            logs[form] = [m.log_time for _, _, m in reader.iter_messages(topics=["/state"])]
        assert meta["start_time_ns"] == str(t0) and meta["start_time"] == "2026-01-02T03:04:05.123456789Z", meta
    rows = int(mango_data.open(str(tmp_path / "ds")).episode_ends[-1])
    assert all(times == [t0 + r * NS // 4 for r in range(rows)] for times in logs.values()), logs
    # more places than the nanosecond: refused, not rounded
    run = mango("export", tmp_path / "ds", "--format", "mcap", "--out", tmp_path / "x.mcap",
                "--start-time", "2026-01-02T03:04:05.1234567891Z", cwd=tmp_path)  # fmt: skip
    assert run.returncode == 2 and "Traceback" not in run.stderr, run.stderr
    assert "gives the time to 10 decimal places; MCAP log times keep nanoseconds (9 places)" in run.stderr
    assert not (tmp_path / "x.mcap").exists()
    # an exact microsecond is written as before
    from mango_data.curation.start_time import iso, parse_start_time

    assert iso(parse_start_time("2026-01-02T03:04:05.25Z")) == "2026-01-02T03:04:05.250000Z"
