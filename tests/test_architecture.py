"""The parts and their allowed imports (docs/architecture.md), checked on the source with ``ast``.

Every import counts, module-level or inside a function: a lazy import is still a dependency, and a cycle through one
is still a cycle."""

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("mango_data", "mango_learn")
CLI = ("mango_data.cli", "mango_learn.cli", "mango_data.cli_support")  # and their submodules
MAX_LINES = 400  # split by responsibility, not by count (issue 30, item 5)


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _is(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _imports(name: str, path: Path) -> set[str]:
    """The project modules ``name`` imports (``from pkg import mod`` is the module; ``from mod import x`` is mod)."""
    out = set()
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for alias in node.names:
                out.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base)
    return {m for m in out if m in MODULES and m != name}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def test_the_graph_sees_the_project():
    """The parse finds every package and the imports the CLIs are known to make (so the rules below can fail)."""
    assert {"mango_data", "mango_learn", "mango_data.cli", "mango_learn.cli", "mango_data.errors"} <= set(MODULES)
    assert "mango_data.cli_support" in GRAPH["mango_learn.cli"]
    assert any(_is(m, "mango_data") for m in GRAPH["mango_learn.cli"])


def test_mango_data_never_imports_the_learner():
    bad = sorted((a, b) for a, deps in GRAPH.items() if _is(a, "mango_data") for b in deps if _is(b, "mango_learn"))
    assert not bad, bad


def test_the_format_package_knows_no_converter_source_curation_or_simulator():
    forbidden = ("mango_data.convert", "mango_data.sources", "mango_data.curation", "mango_data.sim")
    assert any(m.startswith("mango_data.format.") for m in MODULES)  # a package: spec, reader, writer, ...
    bad = sorted((a, b) for a, deps in GRAPH.items() if _is(a, "mango_data.format")
                 for b in deps if any(_is(b, f) for f in forbidden))  # fmt: skip
    assert not bad, bad


def test_sources_only_read():
    """A source module reads a format: it writes no dataset and curates nothing."""
    forbidden = ("mango_data.convert", "mango_data.curation", "mango_data.format.writer", "mango_data.format.publish",
                 "mango_data.sim")  # fmt: skip
    bad = sorted((a, b) for a, deps in GRAPH.items() if _is(a, "mango_data.sources")
                 for b in deps if any(_is(b, f) for f in forbidden))  # fmt: skip
    assert not bad, bad


WRITER = "mango_data.format.writer"
WRITER_INTERNALS = ("mango_data.format.staging", "mango_data.format.publish", "mango_data.format.shards")


def test_only_the_writer_stages_plans_shards_or_publishes():
    """Every dataset is written by ``DatasetWriter``, every export of another format by ``ExportWriter``: nothing else
    imports staging, shard planning or publishing."""
    bad = sorted((a, b) for a, deps in GRAPH.items() if a not in (WRITER, *WRITER_INTERNALS)
                 for b in deps if b in WRITER_INTERNALS)  # fmt: skip
    assert not bad, bad


def _private_imports(path: Path) -> list[str]:
    """``from module import _name`` in ``path``: a private name taken from another module."""
    return [f"{node.module}.{a.name}" for node in ast.walk(ast.parse(path.read_text(), str(path)))
            if isinstance(node, ast.ImportFrom) for a in node.names
            if a.name.startswith("_") and not a.name.startswith("__")]  # fmt: skip


def test_a_cli_imports_only_public_library_functions():
    """A CLI takes public functions of the library: no private name, no writer internals."""
    clis = [m for m in MODULES if any(_is(m, c) for c in CLI)]
    bad = sorted((m, b) for m in clis for b in GRAPH[m] if b in WRITER_INTERNALS)
    bad += sorted((m, b) for m in clis for b in _private_imports(MODULES[m]))
    assert not bad, bad


def test_no_library_module_imports_a_cli():
    bad = sorted((a, b) for a, deps in GRAPH.items() if not any(_is(a, c) for c in CLI)
                 for b in deps if any(_is(b, c) for c in CLI))  # fmt: skip
    assert not bad, bad


def _cycle(package: str) -> list[str] | None:
    """One import cycle among ``package``'s modules, or None (depth-first search, colours)."""
    nodes = [m for m in MODULES if _is(m, package)]
    colour: dict[str, int] = defaultdict(int)  # 0 new, 1 on the stack, 2 done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        stack.append(node)
        for dep in sorted(GRAPH[node]):
            if not _is(dep, package):
                continue
            if colour[dep] == 1:
                return [*stack[stack.index(dep) :], dep]
            if colour[dep] == 0 and (found := visit(dep)):
                return found
        stack.pop()
        colour[node] = 2
        return None

    for node in nodes:
        if colour[node] == 0 and (found := visit(node)):
            return found
    return None


@pytest.mark.parametrize("package", PACKAGES)
def test_no_import_cycle_inside_a_package(package):
    cycle = _cycle(package)
    assert cycle is None, " -> ".join(cycle or [])


def test_a_cycle_would_be_found():
    """The search itself: a made-up two-module cycle is reported."""
    GRAPH["mango_data.errors"].add("mango_data.files")
    try:
        assert _cycle("mango_data") is not None
    finally:
        GRAPH["mango_data.errors"].discard("mango_data.files")
    assert "mango_data.files" not in GRAPH["mango_data.errors"]


def test_no_file_is_over_400_lines():
    long = {name: n for name, path in MODULES.items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, long


# The learner's rooms (docs/architecture.md, "The learner's rooms"): issue 30, items 1 and 5.
TRAINING, EVALUATION, AGENTS = "mango_learn.training", "mango_learn.evaluation", "mango_learn.agents"
FITTING = "mango_learn.training.fitting"  # the one module where training meets evaluation
# What mango_learn.cli may import: the learner's public functions and the data side's public helpers.
LEARNER_CLI_MAY_IMPORT = ("mango_learn", "mango_learn.version", "mango_learn.expert", "mango_learn.sweep",
                          "mango_learn.report", "mango_data.cli_support", "mango_data.errors", "mango_data.numbers",
                          "mango_data.files", "mango_data.factorization")  # fmt: skip


def _learner_violations() -> list[tuple[str, str, str]]:
    """(rule, importer, imported) for every import the learner's rooms forbid."""
    agents_must_not = (TRAINING, EVALUATION, "mango_learn.expert", "mango_learn.run_files", "mango_learn.sweep",
                       "mango_learn.report", *CLI)  # fmt: skip
    evaluation_must_not = (TRAINING, "mango_learn.expert", "mango_learn.sweep", "mango_learn.report", *CLI)
    out = []
    for a, deps in GRAPH.items():
        for b in deps:
            if _is(a, AGENTS) and any(_is(b, f) for f in agents_must_not):
                out.append(("agents import no training, evaluation, run directory or CLI", a, b))
            if _is(a, EVALUATION) and any(_is(b, f) for f in evaluation_must_not):
                out.append(("evaluation imports no training", a, b))
            if _is(a, TRAINING) and a != FITTING and _is(b, EVALUATION):
                out.append(("only fitting joins training and evaluation", a, b))
            if a == "mango_learn.cli" and b not in LEARNER_CLI_MAY_IMPORT:
                out.append(("mango_learn.cli imports only public functions", a, b))
    return sorted(out)


def test_the_learners_rooms_import_only_what_they_may():
    assert {TRAINING, EVALUATION, AGENTS, FITTING, "mango_learn.sampler", "mango_learn.run_files"} <= set(MODULES)
    bad = _learner_violations()
    assert not bad, bad


def test_a_forbidden_learner_import_would_be_found():
    """Each rule above fails on a made-up import that breaks it."""
    made_up = [("mango_learn.agents.base", "mango_learn.training.loop"),
               ("mango_learn.evaluation.policy", "mango_learn.training.loop"),
               ("mango_learn.training.loop", "mango_learn.evaluation.multi_goal"),
               ("mango_learn.cli", "mango_learn.training.fitting"), ("mango_learn.cli", "mango_data.convert.entities")]
    for a, b in made_up:
        GRAPH[a].add(b)
    try:
        found = {(a, b) for _, a, b in _learner_violations()}
    finally:
        for a, b in made_up:
            GRAPH[a].discard(b)
    assert found == set(made_up)
    assert not _learner_violations()


def test_the_learner_cli_takes_only_exported_names():
    """``from mango_learn import x`` in the CLI takes only a name ``mango_learn.__all__`` exports (so a room's
    function reaches the command line only through the public API)."""
    tree = ast.parse((ROOT / "mango_learn" / "__init__.py").read_text())
    exported = next(ast.literal_eval(node.value) for node in tree.body
                    if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in node.targets))
    taken = {a.name for node in ast.walk(ast.parse(MODULES["mango_learn.cli"].read_text()))
             if isinstance(node, ast.ImportFrom) and node.module == "mango_learn" for a in node.names}  # fmt: skip
    assert {"fit", "evaluate", "parse_sets"} <= taken <= set(exported), (taken, exported)

