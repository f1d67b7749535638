"""The one way a Mango dataset is written: ``DatasetWriter`` (converters, curation, imports all go through it).

The whole life of a dataset::

    with DatasetWriter.open(out, force=force, resume=resume) as w:   # --out checked (--force: only a Mango dataset),
                                                                     # staged beside it (locked: --resume finds it)
        w.begin("joint-control", episode_ends, arrays, params, agents, sources,
                shard_rows=shard_rows)                               # whole episodes planned into shards; --resume
                                                                     # checks it continues the same conversion
        w.append(make_block, workers=workers, progress=progress)     # blocks of rows, every array and per-agent
                                                                     # view (``agent_views``), hashed in row order
        manifest = w.close(stats, dataset=dataset, recipe=recipe)    # hashed, manifest last, published atomically

``arrays`` maps each array's name to an ``ArraySpec`` that cuts its rows out of a block (``mango_data.format.shards``);
a failure removes the staging, an interruption leaves it for ``--resume``. ``write_arrays`` is the same life for
arrays already in memory (curation, the import of a Mango export); ``dataset_folder`` publishes a directory of
datasets (``split``) as one. ``interrupted_shards`` says what ``--resume`` would reuse. See docs/format.md.

Another format's export (a Diffusion Policy zarr, a LeRobot or Minari directory) is no Mango dataset, but is
created or replaced on the same terms, through ``ExportWriter``::

    export = ExportWriter.checked(out, force, check_is_export)   # --out checked: --force replaces only what the
                                                                 # export's own check accepts (``export_entries``)
    with export.build() as tmp:                                  # staged beside --out, published when the block
        ...                                                      # ends, removed if it fails
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mango_data import files
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.derived import derived_stats, rebuild_derived
from mango_data.format.publish import REFUSE, RemoteTarget, check_output, finish, prepare_output, publish
from mango_data.format.shards import ArraySpec, Progress, RowBlock, RowRange, Shard, agent_views, plan_shards
from mango_data.format.shards import write_shards as _write_shards
from mango_data.format.staging import ShardEvent, Staging, finished_shards, staging_dir
from mango_data.version import __version__

__all__ = ["REFUSE", "ArraySpec", "DatasetWriter", "ExportWriter", "Progress", "RowBlock", "ShardEvent", "agent_views",
           "dataset_folder", "export_entries", "interrupted_shards", "write_arrays", "writer_workers"]  # fmt: skip


class DatasetWriter:
    """One dataset being written to ``out``: open it (``open``), describe and plan it (``begin``), write its rows
    (``append``), then ``close`` it. The staging directory, ``--resume`` and ``--force`` are its business alone."""

    def __init__(self, out: str | Path, local: Path, target: RemoteTarget | None, staging: Staging,
                 force: bool) -> None:  # fmt: skip
        self.out = out
        self.local = local  # where it is built and published (for a URL: inside a local upload directory)
        self.name = local.name  # the dataset's default name: --out's last component
        self._target = target
        self._staging = staging
        self._force = force
        self._plan: tuple | None = None
        self._written: tuple[list[dict], dict[str, dict]] | None = None

    @classmethod
    @contextmanager
    def open(cls, out: str | Path, force: bool = False, resume: bool = False, on_shard: ShardEvent | None = None,
             resumable: bool = True) -> Iterator[DatasetWriter]:  # fmt: skip
        """A writer for ``out``: checked (nothing there, or ``force`` and a Mango dataset) and staged. A
        ``resumable`` one (a conversion) stages in ``.NAME.partial`` beside ``out``, which an interrupted run leaves
        for ``resume``; otherwise (curation, imports, any URL) in a fresh temporary directory, and an error naming a
        path inside it names that path under ``out``. ``on_shard(index, "reused" | "written")`` hears each shard."""
        if resume and "://" in str(out):
            raise MangoError(f"{out}: --resume needs a local --out (output to a URL is built in a temporary directory)")
        local, target = prepare_output(out, force)
        try:
            with _staged(out, local, target, resume, on_shard, resumable) as staging:
                yield cls(out, local, target, staging, force)
        finally:
            if target is not None:
                files.remove_tree(local.parent)  # the upload build directory prepare_output made

    def begin(self, kind: str, episode_ends: np.ndarray, arrays: dict[str, ArraySpec], params: dict,
              agents: list[dict], sources: list[dict], shard_rows: int = fmt.DEFAULT_SHARD_ROWS,
              block_rows: int = fmt.BLOCK_ROWS, where: str | None = None) -> None:  # fmt: skip
        """What the dataset is (its kind, arrays in hash order, params, agents, source files) and its rows' episode
        ends: whole episodes are packed into shards of at most ``shard_rows`` rows (``where`` names the source in
        the error of a longer episode); a resumed conversion must be this same one."""
        shards = plan_shards(episode_ends, shard_rows, where or str(self.out))
        self._plan = (kind, episode_ends, arrays, params, agents, sources, block_rows, shards)
        self._staging.begin(_conversion_record(kind, sources, params, agents, arrays, block_rows, shards))

    def append(self, make_block: Callable[[int, int], object], workers: int = 1,
               progress: Progress | None = None) -> None:  # fmt: skip
        """Write every row: ``make_block(lo, hi)`` builds what the arrays' ``rows`` read for global rows ``lo .. hi``
        (a ``RowBlock``), ``block_rows`` at a time, with ``workers`` threads hashing and handing them to zarr."""
        if self._plan is None or self._written is not None:
            raise RuntimeError("DatasetWriter.append: call begin() once first, and append() once")
        _, ends, arrays, _, _, _, block_rows, shards = self._plan
        staging = self._staging
        self._written = _write_shards(staging.dataset, shards, ends, arrays, make_block, block_rows, workers,
                                      progress, staging)  # fmt: skip

    def close(self, stats: dict, name: str | None = None, dataset: dict | None = None,
              recipe: str | None = None) -> dict:  # fmt: skip
        """Record the manifest (``stats``: the derived statistics; ``name``: default ``--out``'s last component;
        ``dataset``: the task; ``recipe``) and publish the dataset atomically; return the manifest."""
        if self._plan is None or self._written is None:
            raise RuntimeError("DatasetWriter.close: begin() and append() first")
        kind, ends, _, params, agents, sources, _, _ = self._plan
        entries, logical = self._written
        manifest = _manifest(kind, name or self.name, params, agents, logical, entries, stats, len(ends), dataset,
                             recipe, sources)  # fmt: skip
        finish(self._staging.dataset, self.local, manifest, self._target, self._force)
        return manifest


def writer_workers(shard_rows: int, workers: int | None) -> int:
    """The threads a conversion writes with (None: one per CPU, at most 8), once ``shard_rows`` and ``workers``
    are checked."""
    if shard_rows < 1:
        raise MangoError(f"--shard-rows must be >= 1, got {shard_rows}")
    if workers is not None and workers < 1:
        raise MangoError(f"--workers must be >= 1, got {workers}")
    return workers or min(8, os.cpu_count() or 1)


def interrupted_shards(out: str | os.PathLike) -> tuple[Path, int]:
    """(the staging directory of a conversion to ``out``, how many shards an interrupted one left finished there):
    what ``--resume`` would reuse and a run without it discards. Never raises, never changes anything."""
    return (staging_dir(Path(out)) if "://" not in str(out) else Path(str(out))), finished_shards(out)


def write_arrays(
    out: Path | str,
    arrays: dict[str, np.ndarray],
    episode_ends: np.ndarray,
    base: dict,
    name: str | None = None,
    force: bool = False,
    derived_from: dict | None = None,
    shard_rows: int = fmt.DEFAULT_SHARD_ROWS,
) -> dict:
    """Write a dataset whose arrays are all in memory, with ``base``'s kind, agents and params (plus ``derived_from``,
    the lineage of a curated dataset, unless None: then the params are ``base``'s exactly, as for the import of a
    dataset exported by Mango, whose same arrays and params give the same ``content_sha256``). The arrays derived
    from ``data/state``, ``data/action`` and ``data/goal_index`` are recomputed (in ``arrays``, in place)."""
    if len(episode_ends) == 0:
        raise MangoError(f"{out}: the selection holds no episode; nothing to write")
    kind, agents = base["kind"], base["agents"]
    params = {**base["params"], "derived_from": derived_from} if derived_from is not None else dict(base["params"])
    rebuild_derived(arrays, kind, params, agents)
    names = fmt.expected_array_names(base)[1:]
    specs = {n: ArraySpec(arrays[n].dtype, arrays[n].shape[1:], lambda b, n=n: arrays[n][b.lo : b.hi]) for n in names}
    images = any(n.endswith("/image") or n.startswith("data/images/") for n in names)
    with DatasetWriter.open(out, force, resumable=False) as w:
        w.begin(kind, episode_ends, specs, params, agents, base.get("source", []), shard_rows,
                fmt.IMAGE_BLOCK_ROWS if images else fmt.BLOCK_ROWS)  # fmt: skip
        w.append(RowRange, min(8, os.cpu_count() or 1))
        stats = derived_stats(arrays["data/state"], arrays["data/action"], arrays["data/goal_index"],
                              arrays["data/reward"], agents)  # fmt: skip
        return w.close(stats, name, base.get("dataset"), base.get("recipe"))


@contextmanager
def dataset_folder(out: str | Path, force: bool) -> Iterator[Path]:
    """A directory of datasets (``split``'s parts) built in a staging directory beside ``out``, each written into it
    (``write_arrays`` with ``force`` off), published as one when the block ends; checked like one dataset's output
    (``force`` replaces only a directory of Mango datasets); a failure removes it all and names paths under ``out``."""
    out = Path(out)
    check_output(out, force)
    tmp = files.temporary_dir(out.parent, f".{out.name}.tmp-")
    with _removed_on_failure(tmp, out):
        yield tmp
        publish(tmp, out, force)



@dataclass(frozen=True)
class ExportWriter:
    """An export of another format being written to the local directory ``out``. ``owned(root)`` is the export's
    ownership check: a MangoError naming the first entry of ``root`` that is not its own (``export_entries`` walks
    them, ``REFUSE`` ends the message), as ``--force`` requires before it replaces a directory."""

    out: Path
    force: bool
    owned: Callable[[Path], None]

    @classmethod
    def checked(cls, out: Path, force: bool, owned: Callable[[Path], None]) -> ExportWriter:
        """A writer for ``out``, once ``out`` is checked: nothing there, or ``force`` and what ``owned`` accepts."""
        check_output(out, force, owned=owned)
        return cls(out, force, owned)

    @contextmanager
    def build(self) -> Iterator[Path]:
        """A staging directory beside ``out`` to build the export in: published to ``out`` (``publish`` with the
        export's ownership check) when the block finishes, removed if it fails; a write the system refuses (a full
        disk, a read-only directory) is one MangoError naming the file, and nothing is exported."""
        out = self.out
        tmp = files.temporary_dir(out.parent, f".{out.name}.tmp-")
        try:
            yield tmp
            publish(tmp, out, self.force, owned=self.owned)
        except OSError as exc:
            files.remove_tree(tmp)
            raise MangoError(f"{exc.filename or out}: cannot be written ({exc.strerror or exc}); nothing was "
                             "exported") from None  # fmt: skip
        except BaseException:
            files.remove_tree(tmp)
            raise


def export_entries(root: Path, kind: str) -> Iterator[tuple[Path, tuple[str, ...], bool]]:
    """Every entry under ``root`` (sorted, links never followed) as (path, its parts below ``root``, is a directory),
    for an export's ownership check to judge; a symbolic link is refused at once, as no ``kind`` export holds one."""
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in sorted(dirnames) + sorted(filenames):
            p = Path(dirpath) / name
            if p.is_symlink():
                raise MangoError(f"{p}: is a symbolic link, which no {kind} export holds; {REFUSE}")
            yield p, p.relative_to(root).parts, files.is_real_dir(p)

@contextmanager
def _staged(out: str | Path, local: Path, target: RemoteTarget | None, resume: bool, on_shard: ShardEvent | None,
            conversion: bool) -> Iterator[Staging]:  # fmt: skip
    """The staging directory of a dataset built at ``local`` for ``out``, removed when it is published or fails (a
    failed ``resume`` keeps it, to be resumed again); an interrupted conversion leaves it for ``--resume``."""
    if conversion and target is None:
        staging = Staging.for_output(local, resume)
    else:
        staging = Staging.temporary(local.parent, local.name)
    staging.on_shard = on_shard
    try:
        if conversion:
            yield staging
        else:
            with _removed_on_failure(staging.root, out, staging.dataset):
                yield staging
    except OSError as exc:  # the filesystem refused a write: a full disk, a read-only directory, a quota
        staging.release() if resume else staging.remove()
        raise _write_error(local, exc, resume) from None
    except Exception:
        staging.release() if resume else staging.remove()
        raise
    except BaseException:  # KeyboardInterrupt, SystemExit: interrupted, not failed
        staging.release() if staging.resumable else staging.remove()
        raise
    staging.remove()


def _write_error(out: Path | str, exc: OSError, kept: bool = False) -> MangoError:
    """A write that the filesystem refused, as one line naming the output (and the file, when the OS says)."""
    what = f" ({exc.filename})" if exc.filename else ""
    left = "what was finished is kept for --resume" if kept else "nothing was left behind"
    return MangoError(f"{out}: cannot be written{what}: {exc.strerror or exc}; {left}")


@contextmanager
def _removed_on_failure(tmp: Path, out: Path | str, inner: Path | None = None) -> Iterator[None]:
    """Build in ``tmp`` (the dataset itself in ``inner``, default ``tmp``) for ``out``: if the block fails, ``tmp`` is
    removed; a write the filesystem refused becomes ``_write_error``, and a message naming a path inside the
    dataset names it under ``out`` instead."""
    try:
        yield
    except MangoError as exc:
        files.remove_tree(tmp)
        raise MangoError(str(exc).replace(str(inner or tmp), str(out))) from None
    except OSError as exc:
        files.remove_tree(tmp)
        raise _write_error(out, exc) from None
    except BaseException:
        files.remove_tree(tmp)
        raise


def _conversion_record(kind: str, sources: list[dict], params: dict, agents: list[dict],
                       arrays: dict[str, ArraySpec], block_rows: int, shards: list[Shard]) -> dict:  # fmt: skip
    """What a conversion is, for ``--resume`` to check that it continues the same one: everything its shards'
    bytes depend on."""
    return {
        "kind": kind,
        "tool": {"name": "mango-data", "version": __version__},
        "source": [_recorded_source(s) for s in sources],  # the same bytes moved: the same
        "params": params,
        "agents": agents,
        "arrays": {name: [spec.dtype.name, list(spec.tail)] for name, spec in arrays.items()},
        "block_rows": block_rows,
        "shards": [[s.row_offset, s.rows, len(s.episode_ends)] for s in shards],
    }


def _recorded_source(source: dict) -> dict:
    """A source file as a manifest records it: by name, size, sha256 and format, never by where it was read (a path
    would make the same conversion of the same bytes differ between folders and machines). A source inherited from
    a manifest written before paths were dropped (curation, imports of Mango exports) loses its ``path`` too."""
    return {k: v for k, v in source.items() if k != "path"}


def _manifest(kind: str, name: str, params: dict, agents: list[dict], logical: dict[str, dict],
              shard_entries: list[dict], stats: dict, episodes: int, dataset: dict | None, recipe: str | None,
              sources: list[dict]) -> dict:  # fmt: skip
    """The manifest of a dataset whose shards are written (``logical``: the arrays' {shape, dtype, sha256})."""
    manifest = {
        "format": fmt.FORMAT,
        "format_version": fmt.FORMAT_VERSION,
        "name": name,
        "content_sha256": "",
        "kind": kind,
        "rows": sum(e["rows"] for e in shard_entries),
        "episodes": episodes,
        "dataset": dataset,
        "recipe": recipe,
        "source": [_recorded_source(s) for s in sources],
        "tool": {"name": "mango-data", "version": __version__},
        "params": params,
        "agents": agents,
        "arrays": logical,
        "shards": shard_entries,
        "stats": stats,
    }
    if (created := fmt.created()) is not None:
        manifest["created"] = created  # only from SOURCE_DATE_EPOCH: no wall-clock time by default
    manifest["content_sha256"] = fmt.manifest_content_sha256(manifest)
    return manifest
