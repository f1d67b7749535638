"""The benchmark runner: a section runs, its JSON holds the module's output, every figure has a limit and a ratio."""

from __future__ import annotations

import json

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


def test_table_lines_up_value_limit_and_ratio():
    text = table([_figure("x", "a figure", 2.0, "s", 0.5, "the floor"),
                  _figure("x", "a rate", 3.0, "steps/s", 6.0, "FLOPs", higher_is_better=True)])  # fmt: skip
    lines = text.splitlines()
    assert lines[0].split()[:4] == ["figure", "value", "limit", "ratio"]
    assert "4.00×" in lines[1] and "the floor" in lines[1] and "0.50×" in lines[2]
