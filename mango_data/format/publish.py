"""Where every dataset is created or replaced: checking the output, publishing a finished build, ``--force``.

The rule for ``--force`` is that of a database: it replaces a dataset only if the directory *is* one, that is its
``manifest.json`` parses completely and validates structurally, and every entry in the directory belongs to that
dataset (``manifest.json``, and under ``shards/`` the manifest's shards, each holding only zarr metadata files and
chunk files of the manifest's arrays). Anything else, a single stray file or a symbolic link included, makes it
refuse in one line naming that entry, so ``--force`` can never delete what Mango did not write. A directory of such
datasets (``split``'s output) is replaceable on the same terms.

Local output is swapped in atomically (``exchange``); output to an fsspec URL is uploaded with ``manifest.json``
last (``RemoteTarget``).
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import stat
import sys
from collections.abc import Callable
from pathlib import Path, PurePosixPath

from mango_data import files
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_data.format.manifest import load_manifest

REFUSE = "refusing to replace it, even with --force"


def _zarr_rules(manifest: dict) -> tuple[set[str], set[str], set[str]]:
    """(shard directory names, group/array path prefixes, array names) a dataset's shards may hold."""
    shards = {PurePosixPath(s["path"]).name for s in manifest["shards"]}
    arrays = set(manifest["arrays"])
    prefixes = {"/".join(name.split("/")[:i]) for name in arrays for i in range(1, name.count("/") + 2)}
    return shards, prefixes, arrays


def _belongs(rel: str, is_dir: bool, rules: tuple[set[str], set[str], set[str]]) -> bool:
    """Whether the entry ``rel`` (POSIX path relative to the dataset) is one a Mango dataset of these rules has."""
    shards, prefixes, arrays = rules
    parts = rel.split("/")
    if parts == [fmt.MANIFEST]:
        return not is_dir
    if parts[0] != fmt.SHARD_DIR:
        return False
    if len(parts) == 1:
        return is_dir
    if parts[1] not in shards:
        return False
    inner = parts[2:]
    if not inner:
        return is_dir
    if inner[-1] == "zarr.json" and not is_dir:
        return "/".join(inner[:-1]) in prefixes or len(inner) == 1
    for i in range(1, len(inner)):  # <array>/c/<digits>/...
        if "/".join(inner[:i]) in arrays and inner[i] == "c":
            return all(p.isdigit() for p in inner[i + 1 :]) and (is_dir or len(inner) > i + 1)
    return is_dir and "/".join(inner) in prefixes


def _local_entries(root: Path):
    """(relative POSIX path, is a directory, is a symbolic link) of everything under ``root``, without following
    links."""
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        base = Path(dirpath)
        for name in sorted(dirnames) + sorted(filenames):
            p = base / name
            st = os.lstat(p)
            yield p.relative_to(root).as_posix(), stat.S_ISDIR(st.st_mode), stat.S_ISLNK(st.st_mode)


def _not_a_dataset(exc: MangoError) -> str:
    text = str(exc)
    return f"{text}; {REFUSE}" if "not a Mango" in text else f"{text}, so it is not a Mango dataset; {REFUSE}"


def check_is_dataset(root: Path) -> None:
    """A MangoError (naming the first foreign entry) unless the local directory ``root`` is wholly a Mango
    dataset, as ``--force`` requires before replacing it."""
    if not files.is_real_dir(root):
        raise MangoError(f"{root}: is not a directory (a symbolic link?); {REFUSE}")
    try:
        manifest = load_manifest(str(root))
    except MangoError as exc:
        raise MangoError(_not_a_dataset(exc)) from None
    rules = _zarr_rules(manifest)
    for rel, is_dir, is_link in _local_entries(root):
        if is_link:
            raise MangoError(f"{root / rel}: is a symbolic link, which no Mango dataset holds; {REFUSE}")
        if not _belongs(rel, is_dir, rules):
            raise MangoError(f"{root / rel}: is not part of the Mango dataset at {root}; {REFUSE}")


def check_replaceable(root: Path) -> None:
    """``check_is_dataset``, or every entry of ``root`` is a directory passing it (``split``'s output)."""
    if files.is_real_dir(root) and not files.exists(root / fmt.MANIFEST):
        entries = sorted(root.iterdir())
        if entries and all(files.is_real_dir(p) for p in entries):
            for p in entries:
                check_is_dataset(p)
            return
    check_is_dataset(root)


def check_output(out: Path, force: bool, owned: Callable[[Path], None] | None = None) -> None:
    """Refuse a non-empty ``out`` without ``force``, and with it anything ``owned`` refuses (default
    ``check_replaceable``: a Mango dataset or a directory of them; other outputs, such as a Diffusion Policy export,
    pass their own check)."""
    if files.exists(out) and not files.is_real_dir(out):
        raise MangoError(f"{out}: exists and is not a directory (a file or a symbolic link); choose another --out")
    if files.is_real_dir(out) and any(out.iterdir()):
        if not force:
            raise MangoError(f"{out}: already exists and is not empty; pass --force to replace it")
        (owned or check_replaceable)(out)


def prepare_output(out: str | Path, force: bool) -> tuple[Path, RemoteTarget | None]:
    """Where to build the dataset: ``out`` itself (checked: nothing there, or ``force`` and a Mango dataset), or for
    an fsspec URL a local staging directory and the remote target to upload it to. A malformed
    ``SOURCE_DATE_EPOCH`` is refused here, before anything is written (``spec.created``)."""
    fmt.created()
    if files.is_url(out):
        target = RemoteTarget(str(out))
        target.check(force)
        return files.temporary_dir(Path(os.environ.get("TMPDIR", "/tmp")), "mango-upload-") / target.name, target
    check_output(Path(out), force)
    return Path(out), None


def finish(tmp: Path, out: Path, manifest: dict, target: RemoteTarget | None, replace: bool) -> None:
    """Write the manifest last, then rename ``tmp`` into place (or upload it, manifest last)."""
    try:
        (tmp / fmt.MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    except OSError as exc:
        raise MangoError(f"{tmp / fmt.MANIFEST}: cannot be written ({exc.strerror}); nothing was published") from None
    if target is not None:
        target.upload(tmp)
    else:
        publish(tmp, out, replace)


class RemoteTarget:
    """An fsspec URL as output. Object stores have no atomic rename, so the shards are uploaded first and
    ``manifest.json`` last: a reader sees a dataset only once it is complete. ``--force`` replaces only a Mango
    dataset (the same entry rule as locally) and removes its old manifest (hiding it) before replacing its files."""

    def __init__(self, url: str) -> None:
        import fsspec

        self.url = url.rstrip("/")
        try:
            self.fs, self.path = fsspec.core.url_to_fs(self.url)
        except (ValueError, ImportError) as exc:
            raise files.url_error(url, exc) from None
        self.name = files.component(self.path.rstrip("/").rsplit("/", 1)[-1] or "dataset", "output name", url)

    def check(self, force: bool) -> None:
        if not self.fs.exists(self.path):
            return
        if not self.fs.isdir(self.path):
            raise MangoError(f"{self.url}: exists and is not a directory; choose another --out")
        if not self.fs.ls(self.path):
            return
        if not force:
            raise MangoError(f"{self.url}: already exists and is not empty; pass --force to replace it")
        try:
            manifest = load_manifest(self.url)
        except MangoError as exc:
            raise MangoError(_not_a_dataset(exc)) from None
        rules = _zarr_rules(manifest)
        base = self.path.rstrip("/")
        for entry, info in sorted(self.fs.find(self.path, withdirs=True, detail=True).items()):
            rel = entry.rstrip("/")[len(base) + 1 :]
            if rel and not _belongs(rel, info.get("type") == "directory", rules):
                raise MangoError(f"{self.url}/{rel}: is not part of the Mango dataset at {self.url}; {REFUSE}")

    def upload(self, local: Path) -> None:
        if self.fs.exists(f"{self.path}/{fmt.MANIFEST}"):
            self.fs.rm(f"{self.path}/{fmt.MANIFEST}")
        if self.fs.exists(f"{self.path}/{fmt.SHARD_DIR}"):
            self.fs.rm(f"{self.path}/{fmt.SHARD_DIR}", recursive=True)
        for f in sorted(p for p in local.rglob("*") if p.is_file() and p.name != fmt.MANIFEST):
            self.fs.makedirs(f"{self.path}/{f.parent.relative_to(local).as_posix()}", exist_ok=True)
            self.fs.put_file(str(f), f"{self.path}/{f.relative_to(local).as_posix()}")
        self.fs.put_file(str(local / fmt.MANIFEST), f"{self.path}/{fmt.MANIFEST}")


def exchange(a: Path, b: Path) -> bool:
    """Swap two directories atomically (Linux ``renameat2`` with ``RENAME_EXCHANGE``): at every moment each path
    holds one of the two. False where the system or the filesystem cannot, having changed nothing."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):  # glibc before 2.28, or another C library
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def publish(tmp: Path, out: Path, replace: bool = False, owned: Callable[[Path], None] | None = None) -> None:
    """Rename the finished ``tmp`` to ``out``. Without ``replace`` only an absent or empty ``out`` is taken: when a
    concurrent writer finished first, this one fails and leaves that result alone. With ``replace`` only what
    ``check_replaceable`` accepts is replaced: swapped with ``tmp`` in one atomic step where the system can (so
    ``out`` is never absent), else moved aside first, and then deleted. A reader opening ``out`` gets the old
    dataset or the new one, never a mix; one that opened the old one and reads on gets a MangoError
    (``Dataset.check_unchanged``). ``owned``: the ownership check of another kind of output (``check_output``)."""
    owned = owned or check_replaceable
    old = None
    if files.exists(out) and not (files.is_real_dir(out) and not any(out.iterdir())):
        if not replace:
            raise MangoError(f"{out}: appeared while this ran (another writer finished first); it was left alone")
        owned(out)
        if exchange(tmp, out):
            try:
                owned(tmp)  # what was swapped out: something else may have been put there meanwhile
            except MangoError:
                exchange(tmp, out)  # give it back
                raise
            files.remove_tree(tmp)
            return
        old = files.temporary_dir(out.parent, f".{out.name}.old-")
        os.replace(out, old / "dataset")
    try:
        os.replace(tmp, out)  # onto an absent or empty directory: atomic; onto one just filled by another: fails
    except OSError as exc:
        if old is not None:
            os.replace(old / "dataset", out)
            files.remove_tree(old)
        raise MangoError(f"{out}: another writer finished first ({exc.strerror}); it was left alone") from None
    if old is not None:
        files.remove_tree(old)
