"""docs/pipelines.md, run as written (issue 31, item 2): its input command, its DVC project with DVC itself and its
Makefile with GNU Make, each in a sandbox of its own.

The files (``dvc.yaml``, ``params.yaml``, ``Makefile``) are the page's code blocks whose first line names them, and the
commands are its ``bash`` blocks, read by tests/test_readme.py's parser, so the page and the test cannot drift; only
the training budget is shrunk (SHRINK). DVC comes from ``MANGO_DVC``, the path of a ``dvc`` executable that .ci/run
installs (``dvc==3.67.*``) in a virtual environment of its own; without it the DVC test skips, saying so."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.test_readme import blocks, commands

ROOT = Path(__file__).parents[1]
DOC = ROOT / "docs" / "pipelines.md"
DVC = os.environ.get("MANGO_DVC", "")
# (the page's text, what the test writes instead): the training budget only, as test_readme appends budget flags
SHRINK = {
    "params.yaml": [
        ("steps: 200", "steps: 2"),
        ("batch_size: 256", "batch_size: 16"),
        ('hidden: "256,256"', 'hidden: "32,32"'),
    ],
    "Makefile": [("--steps 200 --batch-size 256 --hidden 256,256", "--steps 2 --batch-size 16 --hidden 32,32")],
}
STAGES = ("convert", "lock", "fit")


def section(title: str | None) -> str:
    """The page's text under ``## title``, up to the next ``## `` heading; None: what comes before the first one."""
    parts = re.split(r"^## (.+)\n", DOC.read_text(), flags=re.M)
    if title is None:
        return parts[0]
    found = {parts[i]: parts[i + 1] for i in range(1, len(parts) - 1, 2)}
    return found[title]


def files(text: str) -> dict[str, str]:
    """The yaml and make blocks of ``text`` whose first line is ``# NAME``, by NAME, budget shrunk."""
    found = {}
    for block in blocks("yaml", text) + blocks("make", text):
        name = re.match(r"# (\S+)\n", block)
        assert name, f"a block without its file name on its first line:\n{block}"
        content = block
        for old, new in SHRINK.get(name[1], []):
            assert content.count(old) == 1, f"{name[1]} in docs/pipelines.md no longer has {old!r} once"
            content = content.replace(old, new)
        found[name[1]] = content
    return found


def test_the_page_names_its_files_and_commands_and_the_readme_links_it():
    assert sorted(files(section("DVC"))) == ["dvc.yaml", "params.yaml"]
    assert sorted(files(section("Make"))) == ["Makefile"]
    assert commands(section(None)) == ["mango-data example antmaze-medium-navigate-v0 --episodes 4 --episode-rows 100 "
                                       "--out raw/antmaze-medium-navigate-v0.npz"]  # fmt: skip
    for title, tools in (("DVC", ("dvc ", "git ", "sed ")), ("Make", ("make", "sed "))):
        cmds = commands(section(title))
        assert cmds and all(c.startswith(tools) for c in cmds), cmds
    assert commands(DOC.read_text()) == commands(section(None)) + commands(section("DVC")) + commands(section("Make"))
    assert "(docs/pipelines.md)" in (ROOT / "README.md").read_text()


@dataclass(frozen=True)
class Step:
    """One of the page's commands, what it printed (stdout and stderr) and the sandbox's files after it."""

    command: str
    output: str
    after: dict[str, tuple[int, int, bytes]]


def snapshot(sandbox: Path) -> dict[str, tuple[int, int, bytes]]:
    """Each file of what the pipeline reads and writes: (inode, mtime in ns, bytes), by its path in the sandbox."""
    paths = [p for top in ("raw", "data", "runs") for p in (sandbox / top).rglob("*") if p.is_file()]
    paths += [p for p in (sandbox / name for name in ("mango.lock", "dvc.lock")) if p.is_file()]
    return {p.relative_to(sandbox).as_posix(): (p.stat().st_ino, p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(paths)}  # fmt: skip


def sh(command: str, sandbox: Path, env: dict, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(["bash", "-c", command], cwd=sandbox, env=env, stdout=subprocess.PIPE,
                       stderr=subprocess.STDOUT, text=True, timeout=300)  # fmt: skip
    if check:
        assert p.returncode == 0, f"{command}\n{p.stdout}"
        assert "Traceback" not in p.stdout, p.stdout
    return p


def run_page(title: str, sandbox: Path, env: dict, transcript: list[str]) -> list[Step]:
    steps = []
    for command in commands(section(title)):
        start = time.perf_counter()
        output = sh(command, sandbox, env).stdout
        transcript.append(f"$ {command}    # {time.perf_counter() - start:.1f} s\n{output}")
        steps.append(Step(command, output, snapshot(sandbox)))
    return steps


def at(steps: list[Step], command: str, n: int = 0) -> tuple[Step, Step]:
    """The n-th step whose command is ``command`` (0: the first) and the step before it."""
    i = [k for k, s in enumerate(steps) if s.command == command][n]
    return steps[i], steps[i - 1]


def converted_hashes(output: str) -> list[str]:
    return re.findall(r"^content_sha256 ([0-9a-f]{64})$", output, flags=re.M)


def pinned(sandbox: Path) -> str:
    (entry,) = tomllib.loads((sandbox / "mango.lock").read_text())["dataset"]
    assert entry["name"] == "ds" and entry["path"] == "data/ds", entry
    return entry["content_sha256"]


@pytest.fixture(scope="module")
def raw_input(tmp_path_factory) -> Path:
    """The page's input, made by its own command (the OGBench simulator), once for both tests."""
    root = tmp_path_factory.mktemp("pipeline-input")
    (command,) = commands(section(None))
    sh(command, root, {**os.environ, "MANGO_OFFLINE": "1", "PATH": tool_path()})
    return root / "raw"


def tool_path(*dirs: Path) -> str:
    return os.pathsep.join([*map(str, dirs), str(Path(sys.executable).parent), os.environ["PATH"]])


def sandbox_with(tmp_path: Path, raw_input: Path, title: str) -> Path:
    sandbox = tmp_path / "project"
    shutil.copytree(raw_input, sandbox / "raw")
    for name, content in files(section(title)).items():
        (sandbox / name).write_text(content)
    return sandbox


@pytest.mark.slow
@pytest.mark.skipif(not DVC, reason="needs DVC: set MANGO_DVC to a dvc 3.67 executable (.ci/run installs one in a "
                    "virtual environment of its own: pip install 'dvc==3.67.*')")  # fmt: skip
def test_the_dvc_project_reruns_only_what_changed(tmp_path, raw_input):
    assert Path(DVC).is_file(), f"MANGO_DVC={DVC} is not a file"
    version = subprocess.run([DVC, "--version"], capture_output=True, text=True, check=True).stdout.strip()
    assert version.startswith("3.67."), version
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "dvc").symlink_to(DVC)  # only dvc from its venv: not that venv's python or pip
    config = tmp_path / "dvc-global"  # no analytics, no update check: nothing leaves the machine
    config.mkdir()
    (config / "config").write_text("[core]\n    analytics = false\n    check_update = false\n")
    env = {**os.environ, "PATH": tool_path(bin_dir), "MANGO_OFFLINE": "1", "DVC_NO_ANALYTICS": "1",
           "DVC_GLOBAL_CONFIG_DIR": str(config), "DVC_SYSTEM_CONFIG_DIR": str(tmp_path / "dvc-system"),
           "DVC_SITE_CACHE_DIR": str(tmp_path / "dvc-site"), "GIT_CONFIG_NOSYSTEM": "1",
           "GIT_AUTHOR_NAME": "Mango", "GIT_AUTHOR_EMAIL": "mango@example.org",
           "GIT_COMMITTER_NAME": "Mango", "GIT_COMMITTER_EMAIL": "mango@example.org"}  # fmt: skip
    sandbox = sandbox_with(tmp_path, raw_input, "DVC")
    transcript = [f"dvc {version}"]
    steps = run_page("DVC", sandbox, env, transcript)
    (tmp_path / "transcript.txt").write_text("\n".join(transcript))  # for the record (pytest --basetemp)

    first, _ = at(steps, "dvc repro")
    for stage in STAGES:
        assert f"Running stage '{stage}'" in first.output, first.output
    (h0,) = converted_hashes(first.output)
    assert first.after["mango.lock"][2].decode().count(f'content_sha256 = "{h0}"') == 1

    # A second dvc repro is a no-op: every stage skipped, no file of the pipeline rewritten
    second, before = at(steps, "dvc repro", 1)
    for stage in STAGES:
        assert f"Stage '{stage}' didn't change, skipping" in second.output, second.output
    assert "Running stage" not in second.output and "Data and pipelines are up to date." in second.output
    assert second.after == before.after

    # An identical forced rebuild: convert really reruns (new files, same bytes), dvc.lock is not updated,
    # and dvc status finds the downstream stages up to date
    forced, before = at(steps, "dvc repro -f -s convert")
    assert "Running stage 'convert'" in forced.output and converted_hashes(forced.output) == [h0], forced.output
    assert "Running stage 'lock'" not in forced.output and "Running stage 'fit'" not in forced.output
    assert "dvc.lock" not in forced.output  # no "Updating lock file 'dvc.lock'"
    manifest = "data/ds/manifest.json"
    assert forced.after[manifest][1] != before.after[manifest][1]  # written again...
    assert {k: v[2] for k, v in forced.after.items()} == {k: v[2] for k, v in before.after.items()}  # ...the same
    status, _ = at(steps, "dvc status")
    assert status.output.strip() == "Data and pipelines are up to date.", status.output

    # A changed seed reruns the conversion, and the lock pins the new content_sha256
    rerun, before = at(steps, "dvc repro", 2)
    for stage in STAGES:
        assert f"Running stage '{stage}'" in rerun.output, rerun.output
    (h1,) = converted_hashes(rerun.output)
    assert h1 != h0 and pinned(sandbox) == h1
    assert before.after["mango.lock"][2].decode().count(h0) == 1
    diff, _ = at(steps, "git diff mango.lock")
    assert f'-content_sha256 = "{h0}"' in diff.output and f'+content_sha256 = "{h1}"' in diff.output, diff.output
    assert "Data and pipelines are up to date." in sh("dvc status", sandbox, env).stdout

    # A change to fit's parameters is a change to fit alone (its command interpolates them)
    params = sandbox / "params.yaml"
    params.write_text(params.read_text().replace("steps: 2\n", "steps: 3\n"))
    status = json.loads(sh("dvc status --json", sandbox, env).stdout)
    assert status == {"fit": [{"changed deps": {"params.yaml": {"fit": "modified"}}}, "changed command"]}, status

    # The gate: a lock pinning another version stops fit before it trains
    lock = sandbox / "mango.lock"
    lock.write_text(lock.read_text().replace(h1, h0))
    p = sh("dvc repro -f -s fit", sandbox, env, check=False)
    assert p.returncode != 0 and "Traceback" not in p.stdout, p.stdout
    assert f"mismatch: data/ds: content_sha256 {h1[:16]}… differs from the {h0[:16]}… mango.lock pins" in p.stdout
    assert "ERROR: failed to reproduce 'fit'" in p.stdout and "trained" not in p.stdout


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU Make (make), not installed")
def test_the_makefile_reruns_by_time(tmp_path, raw_input):
    env = {**os.environ, "PATH": tool_path(), "MANGO_OFFLINE": "1"}
    sandbox = sandbox_with(tmp_path, raw_input, "Make")
    steps = run_page("Make", sandbox, env, [])

    first, _ = at(steps, "make")
    assert "mango-learn fit ihiql data/ds --out runs/ihiql --steps 2" in first.output, first.output
    assert "trained ihiql to step 2 in runs/ihiql" in first.output
    (h0,) = converted_hashes(first.output)
    assert first.after["mango.lock"][2].decode().count(f'content_sha256 = "{h0}"') == 1

    second, before = at(steps, "make", 1)
    assert second.output.strip() == "make: Nothing to be done for 'all'.", second.output
    assert second.after == before.after

    rerun, _ = at(steps, "make", 2)
    (h1,) = converted_hashes(rerun.output)
    assert h1 != h0 and pinned(sandbox) == h1 and "trained ihiql to step 2" in rerun.output

    # What the page says Make cannot do: after an identical rebuild (the lock written the same) it would still
    # verify and fit again (make -n: what it would run)
    lock = (sandbox / "mango.lock").read_bytes()
    (sandbox / "raw" / "antmaze-medium-navigate-v0.npz").touch()
    again = sh("make mango.lock", sandbox, env).stdout
    assert converted_hashes(again) == [h1] and "mango-data lock data/ds > mango.lock" in again, again
    assert (sandbox / "mango.lock").read_bytes() == lock
    would = sh("make -n", sandbox, env).stdout.splitlines()
    assert [c.split(" data/ds")[0] for c in would] == ["mango-data verify", "mango-learn fit ihiql"], would
