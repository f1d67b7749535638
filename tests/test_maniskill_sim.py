"""The maniskill-two-robot example against the real ManiSkill3 simulator (TwoRobotStackCube-v1): the file's layout,
a replay of its actions in a fresh env, conversion to a multi-entity dataset, determinism, and the CLI. Skipped
without mani_skill, or when SAPIEN cannot render (no Vulkan driver)."""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

import mango_data
from mango_data.cli import cli
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.images import resize_frames
from mango_data.sim.maniskill_example import ENV_ID, make_maniskill_example
from tests.helpers import require_maniskill_simulator

require_maniskill_simulator()

pytestmark = [pytest.mark.maniskill, pytest.mark.filterwarnings("ignore::DeprecationWarning:mani_skill")]

EPISODES, STEPS = 2, 10
UIDS = ["panda-0", "panda-1"]
CAMERA = "base_camera"  # TwoRobotStackCube-v1's only sensor camera with robot_uids=("panda", "panda")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("maniskill") / f"{ENV_ID}.h5"
    return make_maniskill_example(out, episodes=EPISODES, episode_rows=STEPS, seed=0)


def test_layout_is_maniskills(recorded):
    meta = json.loads(recorded.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == ENV_ID and meta["env_info"]["max_episode_steps"] == STEPS
    kwargs = meta["env_info"]["env_kwargs"]
    assert kwargs["robot_uids"] == ["panda", "panda"] and kwargs["obs_mode"] == "rgb"
    assert kwargs["control_mode"] == "pd_joint_pos" and kwargs["sim_backend"] == "cpu"
    assert len(meta["episodes"]) == EPISODES
    for n, e in enumerate(meta["episodes"]):
        assert e["episode_id"] == n and e["elapsed_steps"] == STEPS and e["reset_kwargs"] == {"options": {}, "seed": n}
        assert e["control_mode"] == {uid: "pd_joint_pos" for uid in UIDS} and isinstance(e["success"], bool)
    with h5py.File(recorded) as f:
        assert sorted(f) == [f"traj_{n}" for n in range(EPISODES)]
        for n in range(EPISODES):
            g = f[f"traj_{n}"]
            assert sorted(g["actions"]) == UIDS and sorted(g["obs/agent"]) == UIDS
            for uid in UIDS:
                a = g[f"actions/{uid}"]
                assert a.shape == (STEPS, 8) and a.dtype in (np.float32, np.float64)
                assert np.all(np.abs(a[:, 7]) <= 1) and np.isfinite(a[...]).all()
                for key in ("qpos", "qvel"):
                    x = g[f"obs/agent/{uid}/{key}"]
                    assert x.shape == (STEPS + 1, 9) and x.dtype == np.float32
            assert list(g["obs/sensor_data"]) == [CAMERA]
            rgb = g[f"obs/sensor_data/{CAMERA}/rgb"]
            assert rgb.shape == (STEPS + 1, 64, 64, 3) and rgb.dtype == np.uint8
            assert rgb.compression == "gzip" and rgb.compression_opts == 5
            assert rgb[...].std() > 0  # a rendered scene, not a blank frame
            for key, shape in (("extrinsic_cv", (3, 4)), ("cam2world_gl", (4, 4)), ("intrinsic_cv", (3, 3))):
                p = g[f"obs/sensor_param/{CAMERA}/{key}"]
                assert p.shape == (STEPS + 1, *shape) and p.dtype == np.float32
            for key in ("terminated", "truncated", "success"):
                assert g[key].shape == (STEPS,) and g[key].dtype == bool
            assert g["truncated"][-1] and not g["truncated"][:-1].any()  # the time limit is the episode length
            assert not np.array_equal(g["obs/agent/panda-0/qpos"][0], g["obs/agent/panda-0/qpos"][-1])  # it moved
        assert not np.array_equal(f["traj_0/actions/panda-0"][...], f["traj_1/actions/panda-0"][...])


def test_replaying_the_actions_reproduces_the_observations(recorded):
    """Observation 0 is the reset observation and actions[t] leads from observation t to t+1."""
    import gymnasium

    meta = json.loads(recorded.with_suffix(".json").read_text())
    kwargs = {**meta["env_info"]["env_kwargs"], "obs_mode": "state_dict"}  # the same physics, no rendering
    kwargs["robot_uids"] = tuple(kwargs["robot_uids"])
    env = gymnasium.make(ENV_ID, max_episode_steps=meta["env_info"]["max_episode_steps"], **kwargs)
    try:
        with h5py.File(recorded) as f:
            for e in meta["episodes"]:
                g = f[f"traj_{e['episode_id']}"]
                obs, _ = env.reset(**e["reset_kwargs"])
                for t in range(STEPS + 1):
                    for uid in UIDS:
                        np.testing.assert_allclose(obs["agent"][uid]["qpos"][0].numpy(),
                                                   g[f"obs/agent/{uid}/qpos"][t], atol=1e-5)  # fmt: skip
                    if t < STEPS:
                        obs, *_ = env.step({uid: g[f"actions/{uid}"][t] for uid in UIDS})
    finally:
        env.close()


def test_converts_to_a_valid_multi_entity_dataset(recorded, tmp_path):
    out = tmp_path / "ds"
    m = convert_entities([recorded], out, EntityOptions(image_size=32, workers=1))
    assert mango_data.validate(str(out)).ok
    assert [a["name"] for a in m["agents"]] == UIDS
    assert [a["camera"] for a in m["agents"]] == [None, None]  # base_camera is not head_camera_agent<i>: global
    assert m["params"]["global_cameras"] == [CAMERA] and m["dataset"]["env"] == ENV_ID
    assert m["rows"] == EPISODES * (STEPS + 1) and m["episodes"] == EPISODES
    ds = mango_data.open(str(out))
    with h5py.File(recorded) as f:
        frames = np.concatenate([f[f"traj_{n}/obs/sensor_data/{CAMERA}/rgb"][...] for n in range(EPISODES)])
        qpos = np.concatenate([f[f"traj_{n}/obs/agent/panda-1/qpos"][...] for n in range(EPISODES)])
    np.testing.assert_array_equal(ds.array(f"data/images/{CAMERA}"), resize_frames(frames, 32))
    np.testing.assert_array_equal(ds.array("data/agents/1/obs")[:, :9], qpos)


def test_cli_is_deterministic_and_refuses_to_overwrite(recorded, tmp_path):
    out = tmp_path / "out" / "again.h5"
    args = ["example", "maniskill-two-robot", "--out", str(out), "--episodes", "1", "--episode-rows", "4"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    with h5py.File(recorded) as a, h5py.File(out) as b:
        assert list(b) == ["traj_0"]
        for key in ("actions/panda-0", "actions/panda-1", "obs/agent/panda-0/qpos", "obs/agent/panda-1/qvel"):
            np.testing.assert_array_equal(b[f"traj_0/{key}"][...], a[f"traj_0/{key}"][: len(b[f"traj_0/{key}"])])
    again = CliRunner().invoke(cli, args)
    assert again.exit_code == 1 and "already exists" in again.output and "--force" in again.output
    bad = CliRunner().invoke(cli, ["example", "maniskill-two-robot", "--out", str(out.parent / "x.npz")])
    assert bad.exit_code == 1 and ".h5" in bad.output
    assert sorted(p.name for p in out.parent.iterdir()) == ["again.h5", "again.json"]  # no temporary files left


def test_without_vulkan_it_is_one_actionable_line(tmp_path):
    nowhere = str(tmp_path / "no-icd.json")  # the Vulkan loader finds no driver
    env = {**os.environ, "VK_ICD_FILENAMES": nowhere, "VK_DRIVER_FILES": nowhere}
    code = "from mango_data.cli import main; main()"
    r = subprocess.run([sys.executable, "-c", code, "example", "maniskill-two-robot", "--out", str(tmp_path / "x.h5")],
                       env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 1 and "Traceback" not in r.stderr
    line = [x for x in r.stderr.splitlines() if x.startswith("Error:")]
    assert len(line) == 1 and "Vulkan" in line[0] and "pip install" in line[0]
    assert not (tmp_path / "x.h5").exists()
