"""The embedded default job: a small OGBench antmaze dataset, simulated here, converted into Mango shards."""

from __future__ import annotations

from pathlib import Path

from mango_data.convert.joint import ConvertOptions, convert
from mango_data.errors import MangoError
from mango_data.sim.examples import make_example

DEMO_DATASET = "antmaze-medium-navigate-v0"
DEMO_FACTORIZATION = "2x4"


def run_demo(out: str | Path, force: bool = False, progress=None) -> tuple[Path, Path]:
    """Write ``out/<dataset>.npz`` (OGBench's format, from the simulator) and ``out/<dataset>-2x4`` (Mango shards)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise MangoError(f"{out}: exists and is not a directory")
    source = out / f"{DEMO_DATASET}.npz"
    dataset = out / f"{DEMO_DATASET.removesuffix('-v0')}-{DEMO_FACTORIZATION}"
    if not force:
        for p in (source, dataset):
            if p.exists():
                raise MangoError(f"{p}: already exists; pass --force to replace the demo's files")
    make_example(DEMO_DATASET, source, force=True, progress=progress)
    convert(source, dataset, ConvertOptions(factorization=DEMO_FACTORIZATION, force=True), progress=progress)
    return source, dataset
