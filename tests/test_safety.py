"""Data safety through the CLI, as users run it: never delete, write or read outside what is Mango's; every number
checked; what is pinned is what is used (issue 15's principles 1, 2, 3, 5, 6, 8 for mango-data's own commands).

Each case runs the real console script in a subprocess and asserts the exit status, the one-line message naming the
input, that no traceback was printed and that nothing outside the output changed."""

import json
import os
import shutil
import stat
import subprocess
import sys
import tomllib
from pathlib import Path

import fsspec
import pytest

import mango_data
from tests import helpers

ENV = {**os.environ, "MANGO_OFFLINE": "1", "MUJOCO_GL": "egl"}


def mango(*args, timeout=120, cwd=None, umask=None):
    def pre():
        if umask is not None:
            os.umask(umask)

    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          env=ENV, timeout=timeout, cwd=cwd, preexec_fn=pre if umask is not None else None)  # fmt: skip


def refused(p, *needles, status=1, prefix="Error:"):
    """Exit ``status``, no traceback, one ``prefix`` line (``invalid:`` for validate) holding every needle."""
    assert p.returncode == status, (p.stdout, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    errors = [line for line in p.stderr.splitlines() if line.startswith(prefix)]
    assert len(errors) == 1, p.stderr
    for needle in needles:
        assert str(needle) in errors[0], (needle, errors[0])
    return errors[0]


def tree(root: Path) -> dict[str, bytes | str]:
    """Everything under ``root`` (links as their targets), to compare before and after."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel] = f"-> {os.readlink(p)}" if p.is_symlink() else (p.read_bytes() if p.is_file() else "dir")
    return out


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A small OGBench-layout file (the documented layout) and its 2x4 conversion."""
    root = tmp_path_factory.mktemp("safety")
    src = helpers.uneven_episodes(root / "antmaze-medium-navigate-v0.npz", [40, 50, 30, 60])
    out = root / "ds"
    assert mango("convert", src, "-f", "2x4", "--out", out).returncode == 0
    return src, out


# 1. Never delete what Mango did not write ------------------------------------------------------------------------


def test_force_refuses_a_lookalike_dataset_and_deletes_nothing(small, tmp_path):
    """The issue's example: a directory that only looks like a dataset."""
    src, _ = small
    mine = tmp_path / "mine"
    (mine / "p").mkdir(parents=True)
    (mine / "p" / "a.jpg").write_text("x")
    (mine / "manifest.json").write_text('{"format":"mango-shards"}')
    before = tree(mine)
    refused(mango("convert", src, "-f", "2x4", "--out", mine, "--force"),
            f"{mine}/manifest.json: format_version None is not a format version",
            "so it is not a Mango dataset; refusing to replace it, even with --force")  # fmt: skip
    refused(mango("merge", small[1], small[1], "--out", mine, "--force"), "refusing to replace it, even with --force")
    assert tree(mine) == before


def test_force_refuses_a_dataset_holding_a_foreign_file(small, tmp_path):
    src, ds = small
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    (out / "shards" / "shard-00000.zarr" / "notes.txt").write_text("mine")
    (out / "p").mkdir()
    (out / "p" / "a.jpg").write_text("x")
    before = tree(out)
    refused(mango("convert", src, "-f", "2x4", "--out", out, "--force"), f"{out}/p: is not part of the Mango dataset")
    shutil.rmtree(out / "p")
    refused(mango("convert", src, "-f", "2x4", "--out", out, "--force"),
            f"{out}/shards/shard-00000.zarr/notes.txt: is not part of the Mango dataset")  # fmt: skip
    before.pop("p"), before.pop("p/a.jpg")
    assert tree(out) == before
    (out / "shards" / "shard-00000.zarr" / "notes.txt").unlink()
    assert mango("convert", src, "-f", "2x4", "--out", out, "--force", "--seed", "3").returncode == 0
    assert mango_data.validate(str(out)).ok


def test_force_refuses_symbolic_links_in_and_as_the_dataset(small, tmp_path):
    src, ds = small
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years")
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    (out / "shards" / "shard-00000.zarr" / "data" / "link").symlink_to(precious)
    refused(mango("convert", src, "-f", "2x4", "--out", out, "--force"), "data/link: is a symbolic link")
    link = tmp_path / "link-ds"
    link.symlink_to(ds, target_is_directory=True)
    refused(mango("convert", src, "-f", "2x4", "--out", link, "--force"), f"{link}: exists and is not a directory")
    assert (precious / "thesis.tex").read_text() == "years" and mango_data.validate(str(ds)).ok


@pytest.mark.parametrize("kind", ["symlink", "file", "foreign"])
def test_a_staging_path_mango_did_not_make_is_refused(small, tmp_path, kind):
    """``.NAME.partial`` that is a symlink (its target would be emptied), a plain file, or a directory holding
    something staging never holds."""
    src, _ = small
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("keep")
    partial = tmp_path / ".out.partial"
    if kind == "symlink":
        partial.symlink_to(victim, target_is_directory=True)
        needle = "is a symbolic link or a file, not a staging directory Mango made"
    elif kind == "file":
        partial.write_text("mine")
        needle = "is a symbolic link or a file, not a staging directory Mango made"
    else:
        partial.mkdir()
        (partial / "keep.txt").write_text("keep")
        needle = f"{partial}/keep.txt: is not something a conversion's staging directory holds"
    for extra in ([], ["--resume"]):
        refused(mango("convert", src, "-f", "2x4", "--out", tmp_path / "out", *extra), needle)
    assert (victim / "keep.txt").read_text() == "keep"
    if kind == "file":
        assert partial.read_text() == "mine"
    if kind == "foreign":
        assert (partial / "keep.txt").read_text() == "keep"


def test_split_force_replaces_only_a_directory_of_datasets(small, tmp_path):
    _, ds = small
    out = tmp_path / "parts"
    assert mango("split", ds, "--fractions", "0.5,0.5", "--out", out).returncode == 0
    assert mango("split", ds, "--fractions", "0.5,0.5", "--out", out, "--force", "--seed", "1").returncode == 0
    (out / "README").write_text("mine")
    refused(mango("split", ds, "--fractions", "0.5,0.5", "--out", out, "--force"), f"{out}: not a Mango dataset")
    assert (out / "README").read_text() == "mine"


# 2. Never write outside the output ---------------------------------------------------------------------------------


@pytest.mark.parametrize("names", ["../escape,val", "a/b,val", "..,val", "/abs,val", " train,val"])
def test_split_names_must_be_single_names(small, tmp_path, names):
    _, ds = small
    cwd = tmp_path / "work"
    cwd.mkdir()
    refused(mango("split", ds, "--fractions", "0.5,0.5", "--out", "parts", "--names", names, cwd=cwd),
            "--names entry", "must be a single name")  # fmt: skip
    assert list(tmp_path.iterdir()) == [cwd] and list(cwd.iterdir()) == []


def test_url_outputs_stay_urls(small, tmp_path):
    """``memory://…`` is an fsspec URL for convert, and refused (not turned into a local ``memory:`` directory) by
    commands that write local files."""
    src, ds = small
    p = mango("convert", src, "-f", "2x4", "--out", "memory://bucket/ds", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert not (tmp_path / "memory:").exists() and list(tmp_path.iterdir()) == []
    for args in (["example", "antmaze-medium-navigate-v0", "--out", "memory://x.npz"],
                 ["export", ds, "--out", "memory://x.mcap"],
                 ["collect", "antmaze-medium-v0", "--kind", "navigate", "--episodes", "1", "--out", "memory://x.npz"],
                 ["demo", "--out", "memory://demo"]):  # fmt: skip
        refused(mango(*args, cwd=tmp_path), "memory://", "must be a local path, not a URL")
    assert list(tmp_path.iterdir()) == []


def test_convert_to_a_url_in_process_uploads_it(small):
    """The same URL through the library: a dataset in fsspec's memory filesystem that validates."""
    from mango_data.convert.joint import ConvertOptions, convert

    src, _ = small
    url = "memory://safety-bucket/ds"
    try:
        manifest = convert(src, url, ConvertOptions("2x4"))
        assert mango_data.validate(url).ok and mango_data.open(url).content_sha256 == manifest["content_sha256"]
    finally:
        fsspec.filesystem("memory").rm("/safety-bucket", recursive=True)


# 3. Never read outside the input -----------------------------------------------------------------------------------


def test_a_manifest_that_is_a_fifo_is_refused_without_blocking(small, tmp_path):
    _, ds = small
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    (out / "manifest.json").unlink()
    os.mkfifo(out / "manifest.json")
    for command in ("validate", "inspect", "lock"):
        refused(mango(command, out, timeout=60), f"{out}/manifest.json: is not a regular file (a FIFO)",
                prefix="invalid:" if command == "validate" else "Error:")  # fmt: skip


@pytest.mark.parametrize(("text", "needle"), [
    ("[" * 100_000 + "]" * 100_000, "nested more than 64 levels deep"),
    ('{"a":' * 70 + "1" + "}" * 70, "nested more than 64 levels deep"),
    ('{"format": "mango-shards", "x": "' + "y" * 300 + '"', "not valid JSON"),
])  # fmt: skip
def test_hostile_manifests_are_one_line(small, tmp_path, text, needle):
    _, ds = small
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    (out / "manifest.json").write_text(text)
    refused(mango("validate", out), f"{out}/manifest.json", needle, prefix="invalid:")
    refused(mango("inspect", out), f"{out}/manifest.json", needle)


# 5. Every number checked at the boundary ------------------------------------------------------------------------


@pytest.mark.parametrize(("option", "value", "needle"), [
    ("--p-cur", "nan", "must be a finite number"),
    ("--p-traj", "1.5", "must be in [0, 1]"),
    ("--discount", "1", "must be in (0, 1)"),
    ("--discount", "inf", "must be a finite number"),
    ("--reward-hit", "inf", "must be a finite number"),
    ("--reward-miss", "1e39", "does not fit in float32"),
    ("--reward-threshold", "-1", "must be > 0"),
    ("--seed", "-1", "must be in [0, 9.22337e+18]"),
    ("--seed", "1.5", "is not an integer"),
    ("--shard-rows", "0", "must be in [1, "),
    ("--workers", "0", "must be in [1, 256]"),
    ("--neighbour-depth", "99", "must be in [0, 16]"),
])  # fmt: skip
def test_convert_numbers_are_checked(small, tmp_path, option, value, needle):
    src, _ = small
    p = mango("convert", src, "-f", "2x4", "--out", tmp_path / "out", option, value)
    refused(p, f"Invalid value for '{option}'", needle, status=2)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("args", "needle"), [
    (["subsample", "{ds}", "--out", "{out}", "--fraction", "nan"], "must be a finite number"),
    (["subsample", "{ds}", "--out", "{out}", "--episodes", "0"], "must be in [1, "),
    (["split", "{ds}", "--out", "{out}", "--fractions", "nan,1"], "--fractions entry: must be a finite number"),
    (["split", "{ds}", "--out", "{out}", "--fractions", "inf,-inf"], "--fractions entry: must be a finite number"),
    (["filter", "{ds}", "--out", "{out}", "--min-length", "-5"], "must be in [1, "),
    (["export", "{ds}", "--out", "{out}", "--rate", "0"], "must be in (0, 1e+06]"),
    (["export", "{ds}", "--out", "{out}", "--episodes", "0,-1"], "expected comma-separated episode indices"),
    (["plot", "{ds}", "--out", "{out}", "--episode", "-1"], "must be in [0, "),
    (["collect", "antmaze-medium-v0", "--kind", "navigate", "--episodes", "0", "--out", "{out}"], "must be in [1, "),
    (["collect", "antmaze-medium-v0", "--kind", "navigate", "--episodes", "1", "--noise", "nan", "--out", "{out}"],
     "must be a finite number"),
    (["example", "antmaze-medium-navigate-v0", "--out", "{out}", "--episodes", "1e9"], "is not an integer"),
])  # fmt: skip
def test_curation_and_other_numbers_are_checked(small, tmp_path, args, needle):
    _, ds = small
    out = tmp_path / "out"
    p = mango(*[a.format(ds=ds, out=out) for a in args])
    assert p.returncode in (1, 2) and "Traceback" not in p.stderr, p.stderr
    assert needle in p.stderr and not out.exists()


def test_recipes_and_library_options_are_checked_too(small, tmp_path):
    """The same rule holds for the Python API (the reward and goal specs check themselves)."""
    from mango_data.errors import MangoError
    from mango_data.relabel import GoalSampling, RewardSpec

    for make, needle in ((lambda: RewardSpec(hit=float("nan")), "reward hit: must be a finite number"),
                         (lambda: RewardSpec(miss=1e39), "reward miss: 1e+39 does not fit in float32"),
                         (lambda: RewardSpec(threshold=float("inf")), "reward threshold: must be a finite number"),
                         (lambda: GoalSampling(p_cur=float("nan")), "goal probability p_cur: must be a finite"),
                         (lambda: GoalSampling(discount=True), "discount: expected a number, got True"),
                         (lambda: GoalSampling(geometric="yes"), "geometric: expected true or false")):  # fmt: skip
        with pytest.raises(MangoError, match=needle.replace("(", r"\(").replace("+", r"\+")):
            make()


# 6. What trains is what is pinned ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("key", "value"), [
    (("dataset", "name"), "antmaze-giant-navigate-v0"),
    (("dataset", "env"), "antmaze-giant-v0"),
    (("recipe",), "antmaze-giant-navigate-2x4"),
    (("kind",), "multi-entity"),
    (("episodes",), 3),
])  # fmt: skip
def test_editing_what_the_dataset_is_breaks_its_pin(small, tmp_path, key, value):
    """The dataset's name, env and recipe change what ``fit`` and ``eval`` do, so content_sha256 covers them."""
    _, ds = small
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    lock = tmp_path / "mango.lock"
    lock.write_text(mango("lock", out).stdout)
    assert mango("verify", out, "--lock", lock).returncode == 0
    m = json.loads((out / "manifest.json").read_text())
    target = m
    for k in key[:-1]:
        target = target[k]
    target[key[-1]] = value
    (out / "manifest.json").write_text(json.dumps(m))
    for deep in ([], ["--deep"]):
        p = mango("validate", out, *deep)
        assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
        assert any(w in p.stderr for w in ("content_sha256", "manifest says 3", "differ from the format")), p.stderr
    p = mango("verify", out, "--lock", lock)
    assert p.returncode == 1 and "does not validate" in p.stderr, p.stderr
    with pytest.raises(mango_data.MangoError, match="content_sha256 does not match the manifest's"):
        mango_data.open(str(out)).check_identity()


def test_a_per_array_zarr_json_that_disagrees_with_the_consolidated_metadata_is_found(small, tmp_path):
    """Mango reads the consolidated metadata; plain zarr readers each array's own zarr.json."""
    _, ds = small
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    meta = out / "shards" / "shard-00000.zarr" / "data" / "reward" / "zarr.json"
    m = json.loads(meta.read_text())
    m["fill_value"] = 7.0
    meta.write_text(json.dumps(m))
    for deep in ([], ["--deep"]):
        p = mango("validate", out, *deep)
        assert p.returncode == 1, p.stderr
        assert f"{meta}: differs from the shard's consolidated metadata" in p.stderr


def test_arrays_are_verified_as_they_are_read(small, tmp_path):
    """``Dataset.array`` hashes what it decodes: an edited chunk (its zarr checksum made to match) is refused."""
    import numpy as np
    import zarr

    _, ds = small
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    g = zarr.open_group(str(out / "shards" / "shard-00000.zarr"), mode="r+")
    a = g["data/action"]
    values = a[:]
    values[3, 1] += 0.5
    a[:] = values
    with pytest.raises(mango_data.MangoError, match=r"shard-00000.zarr/data/action: checksum mismatch"):
        mango_data.open(str(out)).array("data/action")
    assert np.array_equal(mango_data.open(str(out)).array("data/action", verify=False)[3], values[3])
    assert mango_data.open(str(out)).array("data/state").shape == (180, 29)  # the others still read


def test_lock_two_datasets_of_one_name_both_verify(small, tmp_path):
    src, _ = small
    a, b = tmp_path / "a" / "train", tmp_path / "b" / "train"
    for out, seed in ((a, 1), (b, 2)):
        assert mango("convert", src, "-f", "2x4", "--out", out, "--seed", seed).returncode == 0
    lock = tmp_path / "mango.lock"
    lock.write_text(mango("lock", a, cwd=tmp_path).stdout + mango("lock", b, cwd=tmp_path).stdout)
    pins = tomllib.loads(lock.read_text())["dataset"]
    assert [p["path"] for p in pins] == ["a/train", "b/train"] and pins[0]["name"] == pins[1]["name"]
    for out in (a, b):
        p = mango("verify", out, "--lock", lock)
        assert p.returncode == 0 and p.stdout.startswith(f"ok: {out}"), p.stderr
    c = tmp_path / "c" / "train"
    shutil.copytree(a, c)
    refused(mango("verify", c, "--lock", lock), "pins 2 datasets named", f"none at {c}")


def test_a_name_that_is_not_utf8_keeps_the_lock_file_readable(small, tmp_path):
    _, ds = small
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    m = json.loads((out / "manifest.json").read_text())
    m["name"] = "train\udcff\"\\\n"
    (out / "manifest.json").write_text(json.dumps(m))  # JSON escapes a lone surrogate; Python reads it back
    lock = tmp_path / "mango.lock"
    lock.write_text(mango("lock", out).stdout + mango("lock", ds).stdout)
    pins = tomllib.loads(lock.read_text())["dataset"]
    assert pins[0]["name"] == 'train\\xff"\\\n' and len(pins) == 2
    assert mango("verify", out, "--lock", lock).returncode == 0
    assert mango("verify", ds, "--lock", lock).returncode == 0


# 8. Permissions follow the umask -------------------------------------------------------------------------------


def _modes(root: Path) -> set[int]:
    return {stat.S_IMODE(os.stat(p).st_mode) for p in [root, *root.rglob("*")]}


def test_everything_written_follows_the_umask(small, tmp_path):
    src, ds = small
    assert mango("convert", src, "-f", "2x4", "--out", tmp_path / "c", umask=0o022).returncode == 0
    assert mango("subsample", ds, "--out", tmp_path / "s", "--episodes", 2, umask=0o022).returncode == 0
    assert mango("split", ds, "--fractions", "0.5,0.5", "--out", tmp_path / "p", umask=0o022).returncode == 0
    assert mango("export", ds, "--out", tmp_path / "x.mcap", umask=0o022).returncode == 0
    for name in ("c", "s", "p"):
        assert _modes(tmp_path / name) <= {0o755, 0o644}, (name, {oct(m) for m in _modes(tmp_path / name)})
    assert stat.S_IMODE(os.stat(tmp_path / "x.mcap").st_mode) == 0o644
    assert mango("subsample", ds, "--out", tmp_path / "g", "--episodes", 2, umask=0o002).returncode == 0
    assert _modes(tmp_path / "g") <= {0o775, 0o664}


# 7/9. Write failures and errors that name the input -------------------------------------------------------------


def test_an_output_that_cannot_be_created_is_one_line(small, tmp_path):
    src, ds = small
    (tmp_path / "file").write_text("x")
    refused(mango("convert", src, "-f", "2x4", "--out", tmp_path / "file" / "ds"), f"{tmp_path / 'file'}")
    refused(mango("subsample", ds, "--out", "/proc/mango-cannot/ds", "--episodes", 1), "/proc/mango-cannot")
    assert (tmp_path / "file").read_text() == "x"


@pytest.mark.parametrize(("edit", "needle"), [
    (lambda m: m.__setitem__("dataset", 5), "dataset is not an object of name, split and env strings"),
    (lambda m: m["params"].pop("reward"), "params.reward is not an object"),
    (lambda m: m["params"].pop("factorization"), "params.factorization is not a string"),
    (lambda m: m.__setitem__("stats", "x"), "stats is not an object of per-array numbers"),
    (lambda m: m.__setitem__("name", 5), "name is not a string"),
    (lambda m: m.__setitem__("source", [5]), "source is not a list of files with a name and a sha256"),
    (lambda m: m.__setitem__("kind", 7), "kind is not joint-control or multi-entity"),
    (lambda m: m["agents"][0].__setitem__("joints", [1, 2]), "agents[0].joints is not a list of strings"),
    (lambda m: m["params"].__setitem__("goals", "x"), "params.goals is not an object"),
    (lambda m: m["params"]["reward"].__setitem__("hit", "0"), "params.reward is unusable (reward hit: expected a"),
    (lambda m: m["params"].__setitem__("global_cameras", ["../x"]), "params.global_cameras entry '../x' must be"),
])  # fmt: skip
def test_a_manifest_field_of_the_wrong_type_is_one_line_everywhere(small, tmp_path, edit, needle):
    """Every reader (inspect, plot, curation, export, lock) relies on these types, so opening checks them."""
    _, ds = small
    out = tmp_path / "ds"
    shutil.copytree(ds, out)
    m = json.loads((out / "manifest.json").read_text())
    edit(m)
    (out / "manifest.json").write_text(json.dumps(m))
    for args in (["inspect", out], ["lock", out], ["subsample", out, "--out", tmp_path / "s", "--episodes", 1],
                 ["plot", out, "--out", tmp_path / "p.png"], ["export", out, "--out", tmp_path / "x.mcap"]):
        refused(mango(*args), f"{out}/manifest.json: malformed manifest: {needle}")
    refused(mango("validate", out), needle, prefix="invalid:")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


@pytest.fixture
def full_disk(tmp_path):
    """A 300 KiB tmpfs: writes fail with ENOSPC part way (needs root, as CI runs)."""
    mount = tmp_path / "small"
    mount.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mount)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({p.stderr.strip()}); CI runs as root and can")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def test_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, full_disk):
    src = helpers.uneven_episodes(tmp_path / "antmaze-medium-navigate-v0.npz", [500] * 20)  # 10,000 rows, ~2.4 MB
    ds = tmp_path / "ds"
    assert mango("convert", src, "-f", "2x4", "--out", ds).returncode == 0
    for args, out in ((["convert", src, "-f", "2x4"], "big"), (["merge", ds, ds], "merged"),
                      (["split", ds, "--fractions", "0.5,0.5"], "parts")):  # fmt: skip
        refused(mango(*args, "--out", full_disk / out), f"{full_disk / out}", "No space left on device",
                "nothing was left behind")  # fmt: skip
        assert list(full_disk.iterdir()) == []
