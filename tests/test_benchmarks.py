"""The benchmark runner: a section runs, its JSON holds the module's output, every figure has a limit and a ratio."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.__main__ import _figure, main, table


def test_expert_section_reports_each_figure_beside_its_limit(tmp_path, capsys):
    out = tmp_path / "suite.json"
    main(["expert", "--quick", "--json", str(out), "--workdir", str(tmp_path)])
    result = json.loads(out.read_text())
    assert result["quick"] is True and list(result["sections"]) == ["expert"]
    section = result["sections"]["expert"]
    assert section["benchmark"] == "expert_train" and section["update_matmul_gflop"] > 0
    rows = result["figures"]
    assert [r["what"] for r in rows] == ["SAC update batch 256 fp32", "SAC update batch 256 bf16"]
    for r in rows:
        assert r["limit"] > 0 and r["ratio"] == round(r["value"] / r["limit"], 3) and r["unit"] == "ms"
    assert "SAC update batch 256 bf16" in capsys.readouterr().err


def test_images_section_times_both_encoder_passes_beside_the_flop_limit(tmp_path):
    out = tmp_path / "suite.json"
    main(["images", "--quick", "--json", str(out), "--workdir", str(tmp_path)])
    result = json.loads(out.read_text())
    section = result["sections"]["images"]
    assert section["flops_per_pass"] > 0 and set(section["per_agent_speedup_over_grouped"]) == {"fp32", "bf16"}
    assert [r["what"] for r in result["figures"]] == [f"image encoder fwd+bwd 2×32 32² {p} {m}"
                                                      for p in ("fp32", "bf16") for m in ("per-agent", "grouped")]
    for r in result["figures"]:
        assert r["limit"] > 0 and r["value"] > r["limit"] and r["unit"] == "s"


def test_table_lines_up_value_limit_and_ratio():
    text = table([_figure("x", "a figure", 2.0, "s", 0.5, "the floor"),
                  _figure("x", "a rate", 3.0, "steps/s", 6.0, "FLOPs", higher_is_better=True)])  # fmt: skip
    lines = text.splitlines()
    assert lines[0].split()[:4] == ["figure", "value", "limit", "ratio"]
    assert "4.00×" in lines[1] and "the floor" in lines[1] and "0.50×" in lines[2]


def test_convert_benchmark_measures_the_childs_own_peak_memory(tmp_path):
    """A child exec'd from a large process reports that process's size as its ru_maxrss (Linux keeps the
    pre-exec high-water mark); the benchmark reads the child's own VmHWM instead."""
    import numpy as np

    from benchmarks.convert import run_child

    held = np.ones(600 << 20, dtype=np.uint8)  # this process: 600 MiB more resident
    run = run_child(["--version"], tmp_path / "version.log")
    assert "mango-data, version" in (tmp_path / "version.log").read_text()
    assert 10 << 20 < run.peak_rss_bytes < 300 << 20 < held.nbytes


def test_sampler_gather_limits_read_new_rows_every_call(monkeypatch):
    """Both gather limits of the sampler benchmark draw their rows in advance but read other rows at every call: one
    repeated index measured ~1 MB the caches held, not memory. The row limit reads, per table, as many rows as a
    batch does (6 row groups with HIQL's subgoals)."""
    from types import SimpleNamespace

    import torch

    from benchmarks import train_step

    calls: list[tuple[int, torch.Tensor]] = []
    real = torch.index_select

    def recording(table, dim, index):
        calls.append((table.shape[1] if table.ndim == 2 else 1, index.clone()))
        return real(table, dim, index)

    monkeypatch.setattr(torch, "index_select", recording)
    assert train_step.gather_limit(4 * train_step.BATCH * 3, 5000, torch.device("cpu"), calls=4) > 0
    assert len(calls) == 14 and all(width == 3 and len(index) == train_step.BATCH for width, index in calls)
    assert len({tuple(index.tolist()) for _, index in calls}) == 14

    calls.clear()
    sampler = SimpleNamespace(valid_rows=torch.arange(5000), valid_last=torch.arange(5000),
                              action_table=torch.zeros(5000, 8), global_action=torch.zeros(5000, 8),
                              local_table=torch.zeros(5000, 42))  # fmt: skip
    assert train_step.row_gather_limit(sampler, hierarchical=True, calls=4) > 0
    assert [(w, len(i)) for w, i in calls[:5]] == [(1, 1024), (1, 1024), (8, 1024), (8, 1024), (42, 6 * 1024)]
    local = [tuple(i.tolist()) for w, i in calls if w == 42]
    assert len(local) == 14 and len(set(local)) == 14


def test_side_by_side_publishes_only_what_reproduces_on_a_quiet_machine():
    from benchmarks.side_by_side import markdown_table
    from benchmarks.trust import self_check

    harness = {"mango/ihiql/1x8/small/fp32/eager": 30.0, "ogbench/hiql/small": 26.0}
    assert self_check(harness, {"mango/ihiql/1x8/small/fp32/eager": 28.0, "ogbench/hiql/small": 25.0}, 0.02) == []
    why = self_check(harness, {"mango/ihiql/1x8/small/fp32/eager": 24.0, "ogbench/hiql/small": 25.0}, 0.02)
    assert why == ["mango/ihiql/1x8/small/fp32/eager: 30.00 ms in the harness, 24.00 ms alone (25% apart)"]
    assert self_check(harness, {}, 0.35) == ["other processes used 35% of the pinned CPUs during the rounds"]
    assert self_check(harness, {}, 0.35, True, None, ["1.98", "1.20", "0.90"]) == [
        "other processes used 35% of the pinned CPUs during the rounds (load average 1.98 1.20 0.90 before)"
    ]
    assert self_check(harness, {}, 0.02, True, None, ["1.98", "1.20", "0.90"]) == []
    assert self_check(harness, {}, 0.0, checked=False) == ["--no-self-check: no figure was checked alone"]
    row = {"cpu": "AMD EPYC", "isa": "AVX2", "threads": 1, "ogbench": "hiql", "mango": "ihiql", "factorization": "1x8",
           "batch": 256, "hidden": [256, 256], "precision": "fp32", "mode": "eager", "ogbench_ms": 26.0,
           "mango_ms": 30.0, "ratio": 1.154, "ogbench_gflop_per_s": 54.4, "mango_gflop_per_s": 43.7}  # fmt: skip
    line = markdown_table({"rows": [row]}).splitlines()[2]
    assert line == ("| AMD EPYC (AVX2) | 1 | HIQL | IHIQL | 1x8 | 256, 256×256 | fp32 | eager | 26.0 | 30.0 | 1.15× "
                    "| 54.4 / 43.7 |")  # fmt: skip


def test_side_by_side_names_the_speed_probe_beside_a_figure_that_is_off():
    from benchmarks.trust import self_check, spread

    assert spread([]) == 0.0 and spread([6.5]) == 0.0 and spread([6.5, 6.5, 6.5]) == 0.0
    # inclusive deciles of 1..10: 1.9 and 9.1, median 5.5
    assert spread([float(v) for v in range(10, 0, -1)]) == pytest.approx((9.1 - 1.9) / 5.5)
    harness = {"mango/ihiql/1x8/small/fp32/eager": 30.0, "ogbench/hiql/small": 26.0}
    alone = {"mango/ihiql/1x8/small/fp32/eager": 40.0, "ogbench/hiql/small": 25.0}
    probes = {"mango/ihiql/1x8/small/fp32/eager": (6.5, 9.0), "ogbench/hiql/small": (6.6, 6.4)}
    assert self_check(harness, alone, 0.0, True, probes) == [
        "mango/ihiql/1x8/small/fp32/eager: 30.00 ms in the harness, 40.00 ms alone (25% apart); the speed probe "
        "6.50 ms beside the one, 9.00 beside the other"
    ]
    # the probe is named, not judged: figures that agree pass however the probe moved
    agreeing = {"mango/ihiql/1x8/small/fp32/eager": 30.5, "ogbench/hiql/small": 25.0}
    assert self_check(harness, agreeing, 0.0, True, probes) == []


def test_side_by_side_times_the_speed_probe_before_every_round_on_both_sides_of_its_check(tmp_path):
    """Mango's side alone (no OGBench checkout here): the probe's figures of the harness's rounds and of the fresh
    solo process's come back in the JSON, and the published spread is theirs."""
    import subprocess
    import sys

    from benchmarks.trust import spread

    key = "mango/gcmbc/1x8/small/fp32/eager"
    cmd = [sys.executable, "-m", "benchmarks.side_by_side", "--algos", "gcbc", "--factorizations", "1x8", "--sizes",
           "small", "--modes", "eager", "--precisions", "fp32", "--threads", "1", "--rounds", "2", "--seconds",
           "0.02", "--episodes", "2", "--workdir", str(tmp_path)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=Path(__file__).resolve().parent.parent)
    out = json.loads(done.stdout)
    probe = out["speed_probe"]
    assert probe["matmul"] == [1024, 512, 512]
    assert list(probe["ms_before_rounds"]) == [key] and list(probe["ms_before_solo_rounds"]) == [key]
    every = probe["ms_before_rounds"][key] + probe["ms_before_solo_rounds"][key]
    assert len(every) == 4 and all(0 < ms < 1e4 for ms in every)
    assert probe["spread"] == pytest.approx(spread(every), abs=1e-4)
    assert list(out["solo_ms"]) == [key] and out["rows"][0]["mango_alone_ms"] == out["solo_ms"][key]
    assert out["trusted"] == (not out["untrusted_because"])


def test_side_by_side_script_starts_with_the_standard_library_alone(tmp_path):
    """The OGBench worker runs this file with the JAX interpreter, which has neither torch nor Mango: ``-S`` leaves
    out every site-package, ``-I`` the checkout (a top-level ``from benchmarks…`` import broke the worker once)."""
    import subprocess
    import sys

    script = Path(__file__).resolve().parent.parent / "benchmarks" / "side_by_side.py"
    done = subprocess.run([sys.executable, "-I", "-S", str(script), "--help"], capture_output=True, text=True,
                          cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "--jax-python" in done.stdout


def test_side_by_side_sees_another_process_on_its_cpus():
    import os
    import subprocess
    import sys
    import time

    from benchmarks.trust import LoadWatch

    watch = LoadWatch()
    with watch:
        time.sleep(0.4)
    quiet = watch.share
    cpu = sorted(os.sched_getaffinity(0))[0]
    spinner = subprocess.Popen([sys.executable, "-c", f"import os, time\nos.sched_setaffinity(0, {{{cpu}}})\n"
                                "end = time.monotonic() + 20\nwhile time.monotonic() < end: pass"])  # fmt: skip
    try:
        time.sleep(0.5)
        loaded = LoadWatch()
        with loaded:
            time.sleep(0.6)
    finally:
        spinner.kill()
        spinner.wait()
    assert loaded.share >= 0.7 / len(os.sched_getaffinity(0)), (quiet, loaded.share)
    assert loaded.share > quiet


def test_reference_learning_reuses_one_sides_recorded_seeds(tmp_path):
    """``--reuse-runs``: the recorded seeds of every label not rerun become result files (an existing file is kept,
    a label being rerun is not written), so one side can be rerun against the other's recorded runs."""
    from benchmarks.reference_learning import reuse_runs

    previous = tmp_path / "previous.json"
    runs = {"ogbench-hiql": {"runs": [{"seed": 0, "final_success": 0.48}, {"seed": 1, "final_success": 0.04}]},
            "mango-ihiql-1x2": {"runs": [{"seed": 0, "final_success": 0.4}]}}  # fmt: skip
    previous.write_text(json.dumps({"runs": runs}))
    runs_dir = tmp_path / "runs"
    runs_dir.mkdir()
    (runs_dir / "ogbench-hiql-s1.json").write_text('{"final_success": 0.5}')
    reused = reuse_runs(previous, runs_dir, {"mango-ihiql-1x2"})
    assert reused == {"ogbench-hiql"}
    assert json.loads((runs_dir / "ogbench-hiql-s0.json").read_text()) == {"final_success": 0.48}
    assert json.loads((runs_dir / "ogbench-hiql-s1.json").read_text()) == {"final_success": 0.5}
    assert sorted(p.name for p in runs_dir.iterdir()) == ["ogbench-hiql-s0.json", "ogbench-hiql-s1.json"]


def test_narrow_matmul_times_both_orientations_of_each_head(capsys):
    """``benchmarks/narrow_matmul.py``: each head shape timed as columns and as rows (forward, and forward +
    backward), with the ratio the StackedLinear rule is read from; one JSON object naming the CPU and threads."""
    from benchmarks import narrow_matmul

    narrow_matmul.main(["--threads", "1", "--rounds", "1", "--calls", "1", "--outputs", "1,10"])
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "narrow_matmul" and result["threads"] == 1 and result["cpu"] and result["isa"]
    assert [(r["members"], r["batch"], r["fan_in"], r["fan_out"]) for r in result["rows"]] == [
        (m, b, k, n) for m in (1, 2) for b, k in ((256, 256), (1024, 512)) for n in (1, 10)]
    for r in result["rows"]:
        assert min(r[f"{o}_{p}_us"] for o in ("columns", "rows") for p in ("forward", "forward_backward")) > 0
        assert r["rows_over_columns_forward_backward"] == round(
            r["rows_forward_backward_us"] / r["columns_forward_backward_us"], 2)


def test_layer_norm_affine_times_both_placements_on_the_same_parameters(capsys):
    """``benchmarks/layer_norm_affine.py``: a stacked value MLP timed with its LayerNorm affine on the next weights
    and on the rows, the two built with the same parameters (and checked to agree); one JSON object naming the CPU
    and threads, with the ratio the docs quote."""
    import torch

    from benchmarks import layer_norm_affine

    deferred, rows = layer_norm_affine.mlp_pair(2, (8, 8))
    assert [n.defers_affine for n in deferred.norms] == [True, True]
    assert [n.defers_affine for n in rows.norms] == [False, False]
    for (name, a), (_, b) in zip(deferred.state_dict().items(), rows.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    assert not torch.equal(deferred.norms[0].scale, torch.ones_like(deferred.norms[0].scale))

    layer_norm_affine.main(["--threads", "1", "--rounds", "1", "--calls", "1", "--sizes", "small", "--members", "2"])
    result = json.loads(capsys.readouterr().out)
    assert result["benchmark"] == "layer_norm_affine" and result["threads"] == 1 and result["cpu"] and result["isa"]
    (row,) = result["rows"]
    assert (row["size"], row["batch"], row["hidden"], row["members"]) == ("small", 256, [256, 256], 2)
    assert min(row["affine_on_rows_ms"], row["affine_on_weights_ms"]) > 0
    assert row["weights_over_rows"] == round(row["affine_on_weights_ms"] / row["affine_on_rows_ms"], 3)
