"""Run-directory files written so a crash never leaves a torn one: a temporary file, then a rename."""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch


def atomic_save(state: dict, path: Path) -> None:
    """``torch.save`` to ``path`` through a temporary file (loads with ``torch.load(weights_only=True)``)."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def write_json(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


def truncate_metrics(path: Path, step: int) -> None:
    """Drop lines logged after ``step`` (by a run that stopped before its next checkpoint)."""
    if not path.exists():
        return
    keep = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
    path.write_text("".join(line + "\n" for line in keep))
