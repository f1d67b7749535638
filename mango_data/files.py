"""Every file Mango opens for reading, writes, replaces or deletes goes through here.

The rules, built once:

- **Inputs are regular files.** A FIFO, a device or a socket is refused without being opened for reading (it could
  block forever or stream without end); a symbolic link given by the user is followed (provenance records the
  file's name as given, its size and its sha256, never a path); a file a dataset declares as its own regular file
  is opened with ``follow_links=False``, so no link swapped in after a check is followed either.
- **Structured inputs are bounded.** JSON and TOML files are refused past a size and a nesting depth before they are
  parsed.
- **Names from users or files are single path components** (``split --names``, camera and topic names, …): no
  separators, no ``..``, nothing absolute, so nothing read from a file can place a write elsewhere.
- **URLs stay URLs.** ``memory://x``, ``s3://bucket/ds`` are never turned into local paths (a ``pathlib.Path`` would
  collapse ``//`` into a local directory called ``memory:``).
- **Writes are atomic and follow the umask.** A file is written to a temporary name beside its target, flushed and
  renamed; temporary files and directories get the permissions an ordinary ``open``/``mkdir`` would give (``tempfile``
  makes them 0600 / 0700), so a shared data directory can read what Mango writes.
- **Deletion is of what Mango made.** ``remove_tree`` never follows a symbolic link; callers decide *what* is theirs
  (``mango_data.format.publish`` for datasets, ``mango_learn.files`` for run directories).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
import tempfile
import tomllib
from pathlib import Path

from mango_data.errors import MangoError

MAX_JSON_BYTES = 256 << 20  # a manifest of 100,000 shards is about 300 MiB... far beyond any real one (~3 KiB/shard)
MAX_TOML_BYTES = 1 << 20  # recipes, factorizations, mappings, sweeps, lock files
MAX_DEPTH = 64  # nesting of objects and arrays in any JSON or TOML Mango reads


def is_url(path: object) -> bool:
    """An fsspec URL (``scheme://…``), not a local path."""
    return "://" in str(path)


URL_EXTRAS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs"}  # scheme -> the extra that installs its back-end


def url_error(url: str, exc: Exception) -> MangoError:
    """A URL whose fsspec back-end is missing or that fsspec cannot parse, as one line saying what to install."""
    scheme = str(url).split("://", 1)[0]
    extra = URL_EXTRAS.get(scheme)
    hint = f"; pip install 'mango[{extra}]'" if extra and isinstance(exc, ImportError) else ""
    return MangoError(f"{url}: cannot be opened ({exc}){hint}")


def local_path(path: str | os.PathLike, what: str) -> Path:
    """``path`` as a local path, refusing a URL where only local files make sense (``what`` names the option)."""
    if is_url(path):
        raise MangoError(f"{path}: {what} must be a local path, not a URL")
    return Path(path)


def _umask() -> int:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # not thread-safe, so only where /proc cannot tell
    os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode ``open(…, "w")`` gives a new file under the current umask."""
    return 0o666 & ~_umask()


def dir_mode() -> int:
    """The mode ``mkdir`` gives a new directory under the current umask."""
    return 0o777 & ~_umask()


MAX_NAME_BYTES = 255  # a file name's most bytes on Linux and macOS (NAME_MAX)
MAX_LABEL = 256  # characters of a name that is printed or recorded but never a path (a joint, a topic)


def _control(text: str) -> bool:
    """Whether ``text`` holds a control character (C0, DEL or C1: what moves a terminal's cursor or cuts a line)."""
    return any(ord(c) < 32 or 127 <= ord(c) < 160 for c in text)


def label(name: object, what: str, where: str | None = None, limit: int = MAX_LABEL) -> str:
    """``name`` if it can be printed on one line and recorded: a non-empty string of at most ``limit`` characters,
    valid UTF-8, with no control character and no surrounding spaces (joint and feature names, MCAP topics and
    fields: names that arrive inside foreign data and end up in messages, manifests and ``inspect``); a one-line
    MangoError naming ``what`` otherwise. ``component`` adds the rules of a path component."""
    prefix = f"{where}: " if where else ""
    if not isinstance(name, str) or not name:
        raise MangoError(f"{prefix}{what} {name!r} is not a name")
    if len(name) > limit:
        raise MangoError(f"{prefix}{what} {name[:32]!r}... is {len(name):,} characters long, more than {limit}")
    if _control(name) or name != name.strip():
        raise MangoError(f"{prefix}{what} {name!r} has control characters or surrounding spaces")
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        raise MangoError(f"{prefix}{what} {name!r} is not valid UTF-8") from None
    return name


def component(name: object, what: str, where: str | None = None) -> str:
    """``name`` if it is a single path component (a file or directory name: at most 255 bytes), else a MangoError
    naming ``what``. The one checker of names that become paths, zarr keys or agent names, from users or from the
    files read (camera names, agent uids, LeRobot's feature keys and ``robot_type``)."""
    prefix = f"{where}: " if where else ""
    if not isinstance(name, str) or not name:
        raise MangoError(f"{prefix}{what} {name!r} is not a name")
    bad = (name in (".", "..") or "/" in name or "\\" in name or "\0" in name or name != name.strip()
           or _control(name))  # fmt: skip
    if bad:
        raise MangoError(f"{prefix}{what} {name!r} must be a single name: no '/', '\\', '..', control characters or "
                         "surrounding spaces")  # fmt: skip
    try:
        size = len(name.encode("utf-8"))
    except UnicodeEncodeError:
        raise MangoError(f"{prefix}{what} {name!r} is not valid UTF-8") from None
    if size > MAX_NAME_BYTES:
        raise MangoError(f"{prefix}{what} {name[:32]!r}... is {size:,} bytes long; a file name holds at most "
                         f"{MAX_NAME_BYTES}")  # fmt: skip
    return name


def regular_file(path: str | os.PathLike, what: str = "input") -> Path:
    """The resolved path of an existing regular file: a MangoError for a missing path, a directory, a FIFO, a device
    or a socket (checked with ``stat``, so nothing is opened)."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise MangoError(f"{p}: no such file") from None
    except OSError as exc:
        raise MangoError(f"{p}: cannot be read ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise MangoError(f"{p}: is a directory; expected a file ({what})")
    if not stat.S_ISREG(st.st_mode):
        raise MangoError(f"{p}: is not a regular file (a {_kind(st.st_mode)}); refusing to read it as {what}")
    return p.resolve()


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device"
    if stat.S_ISSOCK(mode):
        return "socket"
    return "special file"


def open_regular(path: str | os.PathLike, what: str, follow_links: bool = True):
    """``path`` opened for binary reading if it is a regular file: ``regular_file`` refuses a FIFO, a device or a
    socket without opening it, the open itself does not block (``O_NONBLOCK``) and the open descriptor is checked
    again, so a FIFO swapped in meanwhile is refused too. With ``follow_links=False`` a symbolic link in ``path``'s
    place is refused by the open itself (``O_NOFOLLOW``), so one swapped in after a caller's check is refused too.
    The caller closes the file."""
    opened = regular_file(path, what) if follow_links else Path(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | (0 if follow_links else getattr(os, "O_NOFOLLOW", 0))
    try:
        fd = os.open(opened, flags)
    except OSError as exc:
        if exc.errno == errno.ELOOP and not follow_links:
            raise MangoError(f"{path}: is a symbolic link; refusing to read it as {what}") from None
        if exc.errno == errno.ENOENT:
            raise MangoError(f"{path}: no such file") from None
        raise MangoError(f"{path}: cannot be read ({exc.strerror})") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        if stat.S_ISDIR(st.st_mode):
            raise MangoError(f"{path}: is a directory; expected a file ({what})")
        raise MangoError(f"{path}: is not a regular file (a {_kind(st.st_mode)}); refusing to read it as {what}")
    return os.fdopen(fd, "rb")


def read_bytes(path: str | os.PathLike, what: str, limit: int, follow_links: bool = True) -> bytes:
    """The bytes of the regular file ``path`` (``open_regular``), refused past ``limit`` bytes without reading
    them."""
    with open_regular(path, what, follow_links) as f:
        size = os.fstat(f.fileno()).st_size
        if size > limit:
            raise MangoError(f"{path}: {size:,} bytes, more than the {limit:,} a {what} may have")
        data = f.read(limit + 1)
    if len(data) > limit:
        raise MangoError(f"{path}: more than the {limit:,} bytes a {what} may have")
    return data


def read_url_bytes(url: str, what: str, limit: int, named: str | None = None) -> bytes:
    """The bytes at the fsspec URL ``url``, refused past ``limit`` bytes (at most ``limit + 1`` are read); a missing
    back-end or an unparsable URL is ``url_error`` (naming ``named``, default ``url``); a missing object stays
    FileNotFoundError for the caller to name."""
    import fsspec

    try:
        with fsspec.open(url, "rb") as f:
            data = f.read(limit + 1)
    except (ImportError, ValueError) as exc:  # no back-end for the scheme, or a URL fsspec cannot parse
        raise url_error(named or url, exc) from None
    if len(data) > limit:
        raise MangoError(f"{url}: more than the {limit:,} bytes a {what} may have")
    return data


def check_depth(obj: object, where: str, limit: int = MAX_DEPTH) -> None:
    """A MangoError if ``obj`` nests objects or arrays more than ``limit`` deep."""
    stack = [(obj, 1)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, dict | list):
            if depth > limit:
                raise MangoError(f"{where}: nested more than {limit} levels deep")
            stack.extend((v, depth + 1) for v in (value.values() if isinstance(value, dict) else value))


def parse_json(text: str | bytes, where: str, limit: int = MAX_JSON_BYTES) -> object:
    """JSON text, bounded in size and depth; a MangoError naming ``where`` otherwise."""
    if len(text) > limit:
        raise MangoError(f"{where}: more than the {limit:,} bytes Mango reads as JSON")
    try:
        obj = json.loads(text)
    except RecursionError:
        raise MangoError(f"{where}: nested more than {MAX_DEPTH} levels deep") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise MangoError(f"{where}: not valid JSON ({exc})") from None
    check_depth(obj, where)
    return obj


def read_json(path: str | os.PathLike, what: str = "JSON file", limit: int = MAX_JSON_BYTES,
              follow_links: bool = True) -> object:  # fmt: skip
    return parse_json(read_bytes(path, what, limit, follow_links), str(path), limit)


def parse_toml(text: str, where: str, limit: int = MAX_TOML_BYTES) -> dict:
    if len(text) > limit:
        raise MangoError(f"{where}: more than the {limit:,} bytes Mango reads as TOML")
    try:
        obj = tomllib.loads(text)
    except RecursionError:
        raise MangoError(f"{where}: nested more than {MAX_DEPTH} levels deep") from None
    except tomllib.TOMLDecodeError as exc:
        raise MangoError(f"{where}: not valid TOML ({exc})") from None
    check_depth(obj, where)
    return obj


def read_toml(path: str | os.PathLike, what: str = "TOML file", limit: int = MAX_TOML_BYTES) -> dict:
    data = read_bytes(path, what, limit)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MangoError(f"{path}: not valid UTF-8 ({exc})") from None
    return parse_toml(text, str(path), limit)


def make_dirs(path: Path) -> None:
    """``mkdir -p`` with the umask's permissions, as a MangoError naming the path if it cannot be made."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise MangoError(f"{path}: exists and is not a directory") from None
    except OSError as exc:
        raise MangoError(f"{exc.filename or path}: cannot create directory ({exc.strerror})") from None


def temporary_dir(parent: Path, prefix: str) -> Path:
    """A fresh, randomly named directory in ``parent`` with the permissions ``mkdir`` would give (``tempfile`` makes
    them 0700). Its creator owns it and removes it with ``remove_tree``."""
    make_dirs(parent)
    try:
        path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    except OSError as exc:
        raise MangoError(f"{parent}: cannot create a directory there ({exc.strerror})") from None
    os.chmod(path, dir_mode())
    return path


def temporary_file(path: Path, suffix: str = ".tmp") -> tuple[int, Path]:
    """An open, empty temporary file beside ``path`` (descriptor and path) with the permissions a new file would get
    (``tempfile`` makes it 0600)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    except OSError as exc:
        raise MangoError(f"{path.parent}: cannot write there ({exc.strerror})") from None
    os.fchmod(fd, file_mode())
    return fd, Path(tmp)


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that ``path`` holds either its old content or the whole new one: a temporary file
    beside it, flushed to disk, then renamed. On failure (a full disk, say) the temporary file is removed and the
    error names ``path``."""
    fd, tmp = temporary_file(path)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise MangoError(f"{path}: cannot be written ({exc.strerror}); nothing was changed") from None
        raise


def write_json_atomic(path: Path, obj: object) -> None:
    write_atomic(path, (json.dumps(obj, indent=1) + "\n").encode())


def is_real_dir(path: Path) -> bool:
    """A directory that is not a symbolic link (``lstat``)."""
    try:
        return stat.S_ISDIR(os.lstat(path).st_mode)
    except OSError:
        return False


def exists(path: Path) -> bool:
    """Anything at ``path``, a dangling symbolic link included (``lstat``)."""
    try:
        os.lstat(path)
    except OSError:
        return False
    return True


def remove_tree(path: Path) -> None:
    """Delete ``path``, a directory Mango made (or a file): a symbolic link is removed itself, never followed, and
    ``shutil.rmtree`` does not follow links inside. Missing is fine."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISDIR(st.st_mode):
        shutil.rmtree(path, ignore_errors=True)
    else:
        Path(path).unlink(missing_ok=True)
