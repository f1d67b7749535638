"""Long, coverage-guided fuzz runs of one reader with atheris (libFuzzer for Python).

    python tests/fuzz/atheris_readers.py READER [libFuzzer options and corpus directories]
    python tests/fuzz/atheris_readers.py dataset -max_total_time=3600 -timeout=60 -rss_limit_mb=4096 corpus/

READER is one of npz, h5, zarr, mcap, dataset: the targets of ``tests/fuzz/test_readers.py``, with the same valid
files, the same mutations (truncation, bit flips, overwritten byte runs; here up to eight per case, drawn from the
fuzzer's input) and the same verdict: each case ends in success or in Mango's own one-line error, leaving no
half-written output. Anything else is a crash, which libFuzzer reports with its traceback and saves as
``crash-<sha1>`` (rerun one with ``python tests/fuzz/atheris_readers.py READER crash-<sha1>``); ``-timeout`` catches
hangs and ``-rss_limit_mb`` unbounded memory. The valid files, each case's output and (unless a corpus directory is
given) a corpus started from 32 seeded random inputs live in ``$TMPDIR/mango-atheris/READER``, emptied at each start.

atheris is optional and not a CI dependency (``pip install atheris``); without it this prints one line and exits 2.
"""

from __future__ import annotations

import importlib
import random
import shutil
import sys
import tempfile
from pathlib import Path

READERS = ("npz", "h5", "zarr", "mcap", "dataset")
MODULES = ("mango_data.sources.ogbench", "mango_data.sources.maniskill", "mango_data.sources.robofactory",
           "mango_data.sources.mcap", "mango_data.sources.mango_mcap", "mango_data.convert.entities",
           "mango_data.convert.joint", "mango_data.format.manifest", "mango_data.format.reader",
           "mango_data.format.validate", "mango_data.format.deep", "mango_data.format.staging")  # fmt: skip


def edits_from(fdp) -> list:
    """One to eight mutations of ``test_readers.mutate``'s kinds, drawn from the fuzzer's bytes."""

    def at() -> float:
        return min(fdp.ConsumeProbability(), 0.999)

    edits = []
    for _ in range(fdp.ConsumeIntInRange(1, 8)):
        kind = fdp.ConsumeIntInRange(0, 2)
        if kind == 0:
            edits.append(("cut", at()))
        elif kind == 1:
            edits.append(("flip", at(), fdp.ConsumeIntInRange(0, 7)))
        else:
            edits.append(("run", at(), fdp.ConsumeIntInRange(1, 64), fdp.ConsumeIntInRange(0, 255)))
    return edits


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[1] not in READERS:
        print(f"usage: {argv[0]} {{{','.join(READERS)}}} [libFuzzer options and corpus directories]", file=sys.stderr)
        return 2
    try:
        import atheris
    except ImportError:
        print("atheris is not installed (pip install atheris); it is only needed for long fuzz runs", file=sys.stderr)
        return 2
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository, for `tests`
    with atheris.instrument_imports(include=["mango_data"]):  # Mango's code gives the coverage that guides
        for module in MODULES:
            importlib.import_module(module)
        from tests.fuzz import test_readers as harness

    reader = argv[1]
    target, parts = harness.TARGETS[reader], harness.PARTS.get(reader)
    root = Path(tempfile.gettempdir()) / "mango-atheris" / reader  # libFuzzer exits the process: reused, not removed
    shutil.rmtree(root, ignore_errors=True)
    (root / "work").mkdir(parents=True)
    originals = harness.make_originals(root / "originals")

    def one_input(data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        part = parts[fdp.ConsumeIntInRange(0, len(parts) - 1)] if parts else None
        target(originals, root / "work", edits_from(fdp), part)

    options = argv[2:]
    if all(a.startswith("-") for a in options):  # no corpus given: start from a few seeded random inputs
        corpus = root / "corpus"
        corpus.mkdir()
        rng = random.Random(0)
        for i in range(32):
            (corpus / f"seed-{i:02d}").write_bytes(rng.randbytes(64))
        options.append(str(corpus))
    atheris.Setup([argv[0], *options], one_input)
    atheris.Fuzz()  # returns only through libFuzzer's exit
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
