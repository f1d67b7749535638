"""`mango_data.sim.actor`: the ant expert loaded without the learner acts exactly as `expert.ant.Expert`, and
refuses a bad file in one line."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from mango_data.errors import MangoError
from mango_data.sim.actor import ExpertActor, shipped_expert_path
from mango_learn.expert.ant import Expert
from mango_learn.expert.ant import shipped_expert_path as learner_shipped_path
from tests.helpers import untrained_expert


def _observations(seed: int, rows: int = 257) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs = rng.normal(0.0, 2.0, (rows, 29))
    obs[:, -2:] /= np.linalg.norm(obs[:, -2:], axis=1, keepdims=True)  # the commanded unit direction
    return obs


@pytest.mark.parametrize("which", ["shipped", "untrained"])
def test_runtime_actor_acts_exactly_as_the_learners_expert(tmp_path, which):
    path = shipped_expert_path() if which == "shipped" else untrained_expert(tmp_path / "expert.pt", seed=3)
    actor, expert = ExpertActor(path), Expert(path)
    assert repr(actor.info) == repr(expert.info)  # (repr: an untrained expert's eval_speed is nan)
    for seed in range(3):
        obs = _observations(seed)
        a, b = actor(obs), expert.act(obs)
        assert a.dtype == b.dtype == np.float64 and a.shape == (len(obs), 8)
        assert a.tobytes() == b.tobytes()
        for row in (0, 100):  # one row at a time, as the collector asks
            assert actor(obs[row : row + 1]).tobytes() == expert.act(obs[row : row + 1]).tobytes()
    clone = pickle.loads(pickle.dumps(actor))  # what collect hands to its worker processes
    assert clone(obs).tobytes() == actor(obs).tobytes()


def test_the_shipped_expert_is_mango_datas_package_data():
    assert learner_shipped_path() == shipped_expert_path()
    assert shipped_expert_path().is_file() and shipped_expert_path().parent.parent.name == "sim"


def test_bad_expert_files_are_one_line_errors(tmp_path):
    with pytest.raises(MangoError, match="no such expert file"):
        ExpertActor(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(MangoError, match=r"junk\.pt: not a Mango expert file"):
        ExpertActor(tmp_path / "junk.pt")
    torch.save({"something": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(MangoError, match="no actor weights"):
        ExpertActor(tmp_path / "other.pt")
    good = torch.load(untrained_expert(tmp_path / "good.pt"), weights_only=True)
    cases = {
        "hidden": ({**good, "hidden": []}, "hidden: expected a non-empty list"),
        "obs_dim": ({**good, "obs_dim": 29.0}, "obs_dim: expected an integer"),
        "missing": ({**good, "actor": {k: v for k, v in good["actor"].items() if k != "mean.bias"}},
                    r"actor weights do not fit \(missing 'mean.bias'\)"),
        "shape": ({**good, "obs_dim": 30}, r"actor weights do not fit \(trunk.layers.0.weight has shape"),
        "extra": ({**good, "actor": {**good["actor"], "x": torch.zeros(1)}}, "unexpected 'x'"),
        "not a tensor": ({**good, "actor": {**good["actor"], "mean.bias": [0.0]}}, "mean.bias is a list"),
    }  # fmt: skip
    for name, (state, message) in cases.items():
        path = tmp_path / f"{name}.pt"
        torch.save(state, path)
        with pytest.raises(MangoError, match=message) as info:
            ExpertActor(path)
        assert "\n" not in str(info.value) and str(path) in str(info.value)
