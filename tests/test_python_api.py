"""The Python API as a library: docs/python.md's examples run as written; `mango_learn.fit` and `load_policy` take
typed keyword arguments and speak of them (not of CLI flags) in their errors; `import mango_data` needs no torch."""

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner

import mango_learn
from mango_data.errors import MangoError
from mango_learn.cli import cli

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "python.md"
BLOCKS = re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
SMALL = dict(batch_size=16, hidden=(16, 16))


def _config(run: Path) -> dict:
    return json.loads((run / "config.json").read_text())


def test_import_mango_data_does_not_import_torch():
    code = "import sys, mango_data, mango_data.relabel, mango_data.format.reader; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_the_docs_have_an_example_of_each_api():
    assert len(BLOCKS) == 3
    assert "mango_data.torch" in BLOCKS[0] and "Sampler(" in BLOCKS[1] and "mango_learn.fit(" in BLOCKS[2]
    assert all(len(b.strip().splitlines()) <= 16 for b in BLOCKS)


@pytest.mark.parametrize("block", range(3))
def test_the_docs_examples_run(block, antmaze_2x4, tmp_path, monkeypatch):
    """Each example, its first ``DATASET = …`` (and ``RUN``) line pointed at a small dataset and a fresh run."""
    code = BLOCKS[block]
    pattern = r'^DATASET(, RUN)? = "[^"]+"(, "[^"]+")?$'
    assert re.search(pattern, code, re.M), "an example sets DATASET (and RUN) on a line of its own"
    code = re.sub(pattern, f"DATASET, RUN = {str(antmaze_2x4)!r}, {str(tmp_path / 'run')!r}", code, flags=re.M)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, f"{DOC}:block{block}", "exec"), {"__name__": "docs_example"})


def test_fit_takes_typed_settings_by_name(antmaze_2x4, tmp_path):
    run = mango_learn.fit("gcmbc", antmaze_2x4, tmp_path / "a", hidden=(32, 32), steps=10)
    assert run.step == 10 and run.config.agent.hidden == (32, 32)
    run = mango_learn.fit("igcivl", str(antmaze_2x4), tmp_path / "b", steps=2, precision="bf16", lr=1e-3,
                          discount=0.95, expectile=0.8, value_p_cur=0.4, value_p_traj=0.4, value_p_rand=0.2,
                          subgoal_steps=5, log_every=1, seed=4, **SMALL)  # fmt: skip
    saved = _config(tmp_path / "b")
    assert saved["train"]["precision"] == "bf16" and saved["train"]["seed"] == 4 and saved["train"]["log_every"] == 1
    assert saved["agent"]["lr"] == 1e-3 and saved["agent"]["expectile"] == 0.8 and saved["agent"]["hidden"] == [16, 16]
    assert saved["agent"]["discount"] == saved["sampler"]["discount"] == 0.95  # one discount, as --set discount
    assert saved["sampler"]["value_p_cur"] == 0.4 and saved["sampler"]["subgoal_steps"] == 5


def test_fit_says_when_bf16_is_emulated_on_this_cpu(antmaze_2x4, tmp_path, monkeypatch):
    """A bf16 run on a CPU without native bf16 matmuls (no AMX or AVX512-BF16) trains slower than fp32: the
    announcement says so; where the CPU has them, or in fp32, it says nothing of it."""
    from mango_learn.training import loop as train

    said = {}
    for native, precision in ((False, "bf16"), (True, "bf16"), (False, "fp32")):
        monkeypatch.setattr(train, "native_bf16", lambda device, native=native: native)
        lines: list[str] = []
        mango_learn.fit("gcmbc", antmaze_2x4, tmp_path / f"{native}-{precision}", steps=1, precision=precision,
                        announce=lines.append, **SMALL)  # fmt: skip
        said[native, precision] = "\n".join(lines)
    assert "note: bf16 is emulated here (a CPU without AMX or AVX512-BF16)" in said[False, "bf16"]
    assert "emulated" not in said[True, "bf16"] and "emulated" not in said[False, "fp32"]


@pytest.mark.parametrize(("kwargs", "message"), [
    (dict(hidden="32,32"), "hidden: expected a non-empty list of integers, got '32,32'"),
    (dict(hidden=(32, 0)), "hidden: must be in [1, 65536], got 0"),
    (dict(lr=-1), "lr: must be > 0, got -1.0"),
    (dict(precision="fp64"), "precision: expected fp32 or bf16, got 'fp64'"),
    (dict(value_p_cur=2.0), "value_p_cur: must be in [0, 1], got 2.0"),
    (dict(compile="yes"), "compile: expected auto or true or false, got 'yes'"),
    (dict(expectile=0.9), "fit: unknown setting 'expectile' for gcmbc; known: "),
    (dict(steps=0), "steps: must be in [1, "),
    (dict(hidden=(8,), sets={"agent.hidden": "8"}), "fit: hidden is given twice, as hidden= and in sets"),
    (dict(value_p_cur=0.9, value_p_traj=0.5, value_p_rand=0.3), "goal probabilities p_cur=0.9"),  # a whole mix
    (dict(value_p_cur=0.9, value_p_rand=0.3), "value_p_cur=0.9, sampler.value_p_rand=0.3: these goal probabilities"),
])  # fmt: skip
def test_fit_refuses_bad_settings_naming_the_argument(kwargs, message, antmaze_2x4, tmp_path):
    with pytest.raises(MangoError) as info:
        mango_learn.fit("gcmbc", antmaze_2x4, tmp_path / "run", **{"steps": 2, **kwargs})
    assert message in str(info.value) and "--" not in str(info.value)
    assert not (tmp_path / "run" / "config.json").exists()


def test_fits_errors_name_arguments_and_the_clis_name_flags(antmaze_2x4, tmp_path):
    out = tmp_path / "run"
    mango_learn.fit("gcmbc", antmaze_2x4, out, steps=2, **SMALL)
    cases = [
        (dict(dataset=antmaze_2x4), "already holds a run; pass resume=True to continue it, force=True to replace it, "
                                    "or choose another out"),
        (dict(dataset=None), "fit: give the dataset to train on (or resume=True to continue the run at out)"),
        (dict(dataset=antmaze_2x4, out="memory://runs/a"), "memory://runs/a: out must be a local path, not a URL"),
        (dict(dataset=None, out=None), "fit: give out, the run directory"),
    ]  # fmt: skip
    for kwargs, message in cases:
        with pytest.raises(MangoError) as info:
            mango_learn.fit("gcmbc", **{"out": out, "steps": 2, **kwargs})
        assert message in str(info.value) and "--" not in str(info.value), info.value
    r = CliRunner().invoke(cli, ["fit", "gcmbc", str(antmaze_2x4), "--out", str(out), "--steps", "2"])
    assert r.exit_code == 1
    assert "pass --resume to continue it, --force to replace it, or choose another --out" in r.output


def test_resume_takes_the_same_settings_and_refuses_changed_ones_by_name(antmaze_2x4, tmp_path):
    out = tmp_path / "run"
    mango_learn.fit("gcmbc", antmaze_2x4, out, steps=2, seed=3, **SMALL)
    run = mango_learn.fit("gcmbc", antmaze_2x4, out, steps=3, seed=3, resume=True, **SMALL)  # the same call again
    assert run.step == 3 and run.config.train.batch_size == 16
    with pytest.raises(MangoError) as info:
        mango_learn.fit("gcmbc", antmaze_2x4, out, steps=4, resume=True, batch_size=32, hidden=(16, 16), lr=1e-3)
    message = str(info.value)
    assert "resume=True continues the run with its own config" in message and "only steps may change" in message
    assert "batch_size (the run has 16, given 32)" in message and "lr (the run has 0.0003, given 0.001)" in message
    assert "hidden" not in message and "--" not in message
    r = CliRunner().invoke(cli, ["fit", "gcmbc", str(antmaze_2x4), "--out", str(out), "--steps", "4", "--resume",
                                 "--batch-size", "16", "--hidden", "16,16", "--seed", "3"])  # fmt: skip
    assert r.exit_code == 0, r.output  # the original command line, with a new --steps
    assert mango_learn.load_policy(out).step == 4
    r = CliRunner().invoke(cli, ["fit", "gcmbc", "--out", str(out), "--steps", "5", "--resume", "--hidden", "8"])
    assert r.exit_code == 1 and "--resume continues the run with its own config" in r.output
    assert "hidden (the run has (16, 16), given (8,))" in r.output and "only --steps may change" in r.output
    with pytest.raises(MangoError, match="--set nonsense: unknown setting for gcmbc"):
        mango_learn.fit("gcmbc", out=out, steps=5, resume=True, sets={"nonsense": "1"})


def test_load_policy_checks_its_arguments(antmaze_2x4, tmp_path):
    out = tmp_path / "run"
    mango_learn.fit("gcmbc", antmaze_2x4, out, steps=4, checkpoint_every=2, **SMALL)
    assert mango_learn.load_policy(out, device="auto").step == 4
    assert mango_learn.load_policy(out, device=torch.device("cpu"), checkpoint=out / "checkpoints" / "step-00000002.pt"
                                   ).step == 2  # fmt: skip
    cases = [
        (dict(device="tpu"), "device: 'tpu' is not a torch device; expected cpu, cuda, cuda:N or auto"),
        (dict(device=3), "device: expected 'cpu', 'cuda', 'cuda:N', 'auto' or a torch.device, got 3"),
        (dict(run="memory://runs/r"), "memory://runs/r: run must be a local path"),
        (dict(run=tmp_path / "none"), "no such run directory"),
        (dict(checkpoint=tmp_path / "x.pt"), "x.pt: no checkpoint"),
    ]
    if not torch.cuda.is_available():
        cases.append((dict(device="cuda"), "device='cuda': no CUDA device is available"))
    for kwargs, message in cases:
        with pytest.raises(MangoError) as info:
            mango_learn.load_policy(**{"run": out, **kwargs})
        assert message in str(info.value), info.value


def test_the_docstrings_list_every_argument():
    import mango_data.torch as mt

    for function in (mango_learn.fit, mango_learn.load_policy):
        doc = inspect.getdoc(function)
        missing = [p for p in inspect.signature(function).parameters if p not in doc]
        assert not missing, (function.__name__, missing)
    shared = inspect.getdoc(mt.TransitionDataset)  # the others refer to it for the arguments they share
    for cls in (mt.TransitionDataset, mt.WindowDataset, mt.ShardStream):
        doc = inspect.getdoc(cls) + shared
        missing = [p for p in inspect.signature(cls).parameters if f"``{p}``" not in doc]
        assert not missing, (cls.__name__, missing)
