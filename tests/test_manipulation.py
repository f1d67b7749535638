"""Manipulation sources (ManiSkill / RoboFactory .h5, RoboFactory's per-agent DP zarr) into multi-entity shards:
exact values against the source, images, rewards, goal stages, determinism, and bad input."""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from PIL import Image

import mango_data
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.errors import MangoError
from mango_data.images import resize_frames
from mango_data.recipes import find_source, get_recipe, recipes
from mango_data.relabel import GoalStages
from tests import helpers

STEPS = [5, 7, 4]


@pytest.fixture
def h5_file(tmp_path):
    return helpers.maniskill_h5(tmp_path / "src" / "LiftBarrier-rf.h5", STEPS)


def convert(sources, out, **kw):
    return convert_entities([str(s) for s in sources], out, EntityOptions(**{"image_size": 16, "workers": 1, **kw}))


def test_h5_rows_match_the_source_exactly(h5_file, tmp_path):
    m = convert([h5_file], tmp_path / "ds", goal_stages=GoalStages.parse("success"))
    assert m["kind"] == "multi-entity" and m["rows"] == sum(t + 1 for t in STEPS) and m["episodes"] == 3
    assert [a["name"] for a in m["agents"]] == ["panda-0", "panda-1"]
    assert [a["camera"] for a in m["agents"]] == ["head_camera_agent0", "head_camera_agent1"]
    assert m["params"]["global_cameras"] == ["head_camera_global"] and m["dataset"]["env"] == "LiftBarrier-rf"
    ds = mango_data.open(str(tmp_path / "ds"))
    np.testing.assert_array_equal(ds.episode_ends, np.cumsum([t + 1 for t in STEPS]))
    state, action = ds.array("data/state"), ds.array("data/action")
    with h5py.File(h5_file) as f:
        for e, t in enumerate(STEPS):
            lo = sum(s + 1 for s in STEPS[:e])
            g = f[f"traj_{e}"]
            for k, uid in enumerate(("panda-0", "panda-1")):
                obs = np.concatenate([g[f"obs/agent/{uid}/qpos"][...], g[f"obs/agent/{uid}/qvel"][...]], axis=1)
                np.testing.assert_array_equal(state[lo : lo + t + 1, 18 * k : 18 * (k + 1)], obs)
                np.testing.assert_array_equal(action[lo : lo + t, 8 * k : 8 * (k + 1)],
                                              g[f"actions/{uid}"][...].astype(np.float32))  # fmt: skip
                np.testing.assert_array_equal(ds.array(f"data/agents/{k}/obs")[lo : lo + t + 1], obs)
                frames = g[f"obs/sensor_data/head_camera_agent{k}/rgb"][...]
                np.testing.assert_array_equal(ds.array(f"data/agents/{k}/image")[lo : lo + t + 1],
                                              resize_frames(frames, 16))  # fmt: skip
            assert not action[lo + t].any()  # the final observation has no action
            np.testing.assert_array_equal(ds.array("data/success")[lo + 1 : lo + t + 1], g["success"][...])
            glob = g["obs/sensor_data/head_camera_global/rgb"][...]
            np.testing.assert_array_equal(ds.array("data/images/head_camera_global")[lo : lo + t + 1],
                                          resize_frames(glob, 16))  # fmt: skip
    valid = ds.array("data/valid")
    assert valid.sum() == sum(STEPS) and not valid[ds.episode_ends - 1].any()
    gi = ds.array("data/goal_index")
    np.testing.assert_array_equal(ds.array("data/goal"), state[gi])
    np.testing.assert_array_equal(ds.array("data/agents/1/goal"), state[gi][:, 18:36])
    reward = ds.array("data/reward")
    assert reward.shape == (ds.num_rows, 2)
    np.testing.assert_array_equal(reward[:, 0], np.where(gi == np.arange(ds.num_rows), 0.0, -1.0))
    stages = ds.array("data/stage_goal_index")
    # episode 0: 6 rows, success from row 3 on (the last 3 of 5 steps): stages at 0.2..1.0 of the way to row 3
    np.testing.assert_array_equal(stages[0], [1, 1, 2, 2, 3])
    assert mango_data.validate(str(tmp_path / "ds")).ok


def test_output_is_identical_whatever_the_workers_and_shard_size(h5_file, tmp_path):
    a = convert([h5_file], tmp_path / "a", workers=1)
    b = convert([h5_file], tmp_path / "b", workers=3, shard_rows=9)
    assert len(b["shards"]) > 1 and a["content_sha256"] == b["content_sha256"]
    for name in a["arrays"]:
        assert a["arrays"][name]["sha256"] == b["arrays"][name]["sha256"], name
    assert mango_data.validate(str(tmp_path / "b")).ok


def test_agents_are_discovered_from_the_keys(tmp_path):
    uids = ("left_arm-7", "mid_arm-8", "right_arm-9")  # neither two agents nor a panda- prefix
    cams = ("head_camera_agent0", "head_camera_agent1", "head_camera_agent2", "overview")
    src = helpers.maniskill_h5(tmp_path / "three.h5", [3, 4], uids=uids, cameras=cams)
    m = convert([src], tmp_path / "ds")
    assert [a["name"] for a in m["agents"]] == list(uids)
    assert [a["camera"] for a in m["agents"]] == list(cams[:3]) and m["params"]["global_cameras"] == ["overview"]
    assert [a["action_columns"][0] for a in m["agents"]] == [0, 8, 16]
    assert mango_data.validate(str(tmp_path / "ds")).ok


def test_single_agent_maniskill_layout(tmp_path):
    src = helpers.maniskill_h5(tmp_path / "PickCube-v1.h5", [4, 3], cameras=("base_camera",), single_agent=True,
                               env_id="PickCube-v1")  # fmt: skip
    m = convert([src], tmp_path / "ds")
    assert [a["name"] for a in m["agents"]] == ["agent"] and m["agents"][0]["camera"] is None
    assert m["params"]["global_cameras"] == ["base_camera"] and m["dataset"]["env"] == "PickCube-v1"
    ds = mango_data.open(str(tmp_path / "ds"))
    with h5py.File(src) as f:
        np.testing.assert_array_equal(ds.array("data/action")[:4], f["traj_0/actions"][...])


def test_no_images_with_image_size_zero(h5_file, tmp_path):
    m = convert([h5_file], tmp_path / "ds", image_size=0)
    assert not any("image" in name for name in m["arrays"]) and m["params"]["image_size"] == 0
    assert mango_data.validate(str(tmp_path / "ds")).ok


def test_distance_reward_is_per_agent(h5_file, tmp_path):
    from mango_data.relabel import RewardSpec

    m = convert([h5_file], tmp_path / "ds", reward=RewardSpec("distance", threshold=6.0))
    ds = mango_data.open(str(tmp_path / "ds"))
    state, gi, reward = ds.array("data/state"), ds.array("data/goal_index"), ds.array("data/reward")
    for k, agent in enumerate(m["agents"]):
        cols = agent["obs_columns"]
        d = np.linalg.norm(state[gi][:, cols].astype(np.float64) - state[:, cols], axis=1)
        np.testing.assert_array_equal(reward[:, k], np.where(d <= 6.0, 0.0, -1.0))
    assert (reward[:, 0] != reward[:, 1]).any()  # local rewards differ between the arms
    assert mango_data.validate(str(tmp_path / "ds")).ok


def test_robofactory_dp_zarr_files_together(tmp_path):
    paths = helpers.robofactory_zarr(tmp_path / "zarr", [5, 6, 4])
    m = convert(list(reversed(paths)), tmp_path / "ds")  # any order
    assert m["rows"] == 15 and [a["name"] for a in m["agents"]] == ["Agent0", "Agent1"]
    assert m["dataset"] == {"name": "LiftBarrier-rf", "split": "train", "env": "LiftBarrier-rf"}
    ds = mango_data.open(str(tmp_path / "ds"))
    import zarr

    for k, p in enumerate(paths):
        g = zarr.open_group(str(p), mode="r")
        np.testing.assert_array_equal(ds.array(f"data/agents/{k}/obs"), g["data/state"][...])
        np.testing.assert_array_equal(ds.array(f"data/agents/{k}/action"), g["data/action"][...])
        nhwc = g["data/head_camera"][...].transpose(0, 2, 3, 1)
        np.testing.assert_array_equal(ds.array(f"data/agents/{k}/image"), resize_frames(nhwc, 16))
    assert ds.array("data/valid").tolist() == [True] * 4 + [False] + [True] * 5 + [False] + [True] * 3 + [False]
    assert mango_data.validate(str(tmp_path / "ds")).ok


def test_resize_is_an_area_average():
    frame = np.zeros((1, 4, 4, 3), dtype=np.uint8)
    frame[0, :2, :2] = 200  # one 2x2 block bright
    frame[0, 2:, 2:] = [10, 20, 30]
    out = resize_frames(frame, 2)
    assert out.shape == (1, 2, 2, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out[0, 0, 0], [200, 200, 200])
    np.testing.assert_array_equal(out[0, 1, 1], [10, 20, 30])
    np.testing.assert_array_equal(out[0, 0, 1], [0, 0, 0])
    big = np.random.default_rng(0).integers(0, 256, (2, 24, 32, 3), dtype=np.uint8)
    stretched = np.asarray(Image.fromarray(big[1]).resize((8, 8), Image.Resampling.BOX))
    np.testing.assert_array_equal(resize_frames(big, 8, "stretch")[1], stretched)
    cropped = np.asarray(Image.fromarray(big[1][:, 4:28]).resize((8, 8), Image.Resampling.BOX))  # the centred 24x24
    np.testing.assert_array_equal(resize_frames(big, 8, "crop")[1], cropped)
    np.testing.assert_array_equal(resize_frames(big, 8)[1], cropped)  # crop is the default
    padded = resize_frames(big, 8, "pad")[1]  # 32 wide -> 8, so 24 high -> 6, centred: rows 1..6
    assert not padded[0].any() and not padded[7].any()
    np.testing.assert_array_equal(padded[1:7], np.asarray(Image.fromarray(big[1]).resize((8, 6), Image.Resampling.BOX)))
    tall = np.ascontiguousarray(big.transpose(0, 2, 1, 3))  # 32 high, 24 wide: the bands are columns
    np.testing.assert_array_equal(resize_frames(tall, 8, "pad")[1][:, 1:7],
                                  np.asarray(Image.fromarray(tall[1]).resize((6, 8), Image.Resampling.BOX)))
    assert not resize_frames(tall, 8, "pad")[:, :, [0, 7]].any()
    np.testing.assert_array_equal(resize_frames(tall, 8, "crop")[1],
                                  np.asarray(Image.fromarray(tall[1][4:28]).resize((8, 8), Image.Resampling.BOX)))
    square = big[:, :, :24]
    assert len({resize_frames(square, 8, fit).tobytes() for fit in ("crop", "pad", "stretch")}) == 1  # all agree
    for fit in ("crop", "pad", "stretch"):  # already the size: unchanged
        assert resize_frames(big[:, :8, :8], 8, fit).tobytes() == big[:, :8, :8].tobytes()


def test_goal_stages():
    ends = np.array([6, 11])
    success = np.zeros(11, dtype=bool)
    success[3:6] = True  # episode 0 succeeds at row 3; episode 1 never
    np.testing.assert_array_equal(GoalStages.parse("success").rows(ends, success)[[0, 6]],
                                  [[1, 1, 2, 2, 3], [7, 8, 8, 9, 10]])  # fmt: skip
    np.testing.assert_array_equal(GoalStages.parse("0,0.5,1").rows(ends, success)[0], [0, 2, 5])
    assert GoalStages.parse("success:0.5,1") == GoalStages("success", (0.5, 1.0))
    with pytest.raises(MangoError, match="fractions must increase"):
        GoalStages.parse("1,0.5")
    with pytest.raises(MangoError, match="expected fractions"):
        GoalStages.parse("half")


def test_recipes_for_the_two_manipulation_tasks(tmp_path):
    assert len(recipes()) == 47
    lift = get_recipe("lift-barrier")
    assert (lift.kind, lift.env, lift.image_size, lift.goal_stages) == ("manipulation", "LiftBarrier-rf", 64, "success")
    assert get_recipe("place-food").family == "asynchronous"
    with pytest.raises(MangoError, match=r"PlaceFood-rf\.h5: not found; RoboFactory's demos are generated"):
        find_source(get_recipe("place-food"), tmp_path)
    helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", [3])
    assert find_source(lift, tmp_path) == tmp_path / "LiftBarrier-rf.h5"


def mango(*args):
    return subprocess.run([sys.executable, "-m", "mango_data.cli", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, "MANGO_OFFLINE": "1"})  # fmt: skip


def test_cli_converts_inspects_and_validates(h5_file, tmp_path):
    p = mango("convert", "--recipe", "lift-barrier", "--source-dir", h5_file.parent, "--out", tmp_path / "ds",
              "--image-size", "8")  # fmt: skip
    assert p.returncode == 0, p.stderr
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert m["recipe"] == "lift-barrier" and m["params"]["goal_stages"]["anchor"] == "success"
    assert m["arrays"]["data/agents/0/image"]["shape"] == [m["rows"], 8, 8, 3]
    p = mango("inspect", tmp_path / "ds")
    assert p.returncode == 0 and "goal stages     5 per episode" in p.stdout and "head_camera_agent1" in p.stdout
    assert mango("validate", tmp_path / "ds").returncode == 0
    p = mango("convert", h5_file, "--out", tmp_path / "x", "-f", "2x4")
    assert p.returncode == 1 and "drop --factorization 2x4" in p.stderr and "Traceback" not in p.stderr


def _broken(tmp_path, edit):
    src = helpers.maniskill_h5(tmp_path / "bad" / "LiftBarrier-rf.h5", [4, 5])
    with h5py.File(src, "a") as f:
        edit(f)
    return src


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda f: f.__delitem__("traj_1/actions/panda-1"), "traj_1: missing 'actions/panda-1'"),
        (lambda f: (f.__delitem__("traj_1/obs/agent/panda-0/qpos"),
                    f.create_dataset("traj_1/obs/agent/panda-0/qpos", data=np.zeros((5, 9), np.float32))),
         "traj_1: 'obs/agent/panda-0/qpos' has shape (5, 9); expected (6, D)"),
        (lambda f: f.__delitem__("traj_0/obs/sensor_data/head_camera_agent1"),
         "traj_0: no camera for agent(s) head_camera_agent1"),
        (lambda f: f.__delitem__("traj_1/obs/sensor_data/head_camera_global/rgb"),
         "traj_1: missing 'obs/sensor_data/head_camera_global/rgb'"),
        (lambda f: (f.__delitem__("traj_0/actions/panda-0"),
                    f.create_dataset("traj_0/actions/panda-0", data=np.zeros(4))),  # RecordEpisodeMA's (T,) bug
         "traj_0: 'actions/panda-0' has shape (4,); expected (T, action dims)"),
        (lambda f: f["traj_1/actions/panda-0"].__setitem__((2, 3), np.nan), "'actions/panda-0' holds NaN"),
    ],
)  # fmt: skip
def test_bad_trajectories_give_one_line_errors(tmp_path, edit, message):
    src = _broken(tmp_path, edit)
    with pytest.raises(MangoError) as err:
        convert([src], tmp_path / "out")
    assert message in str(err.value) and str(src) in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.tmp-*"))


def test_corrupt_or_truncated_h5_and_bad_zarr_sets(h5_file, tmp_path):
    data = h5_file.read_bytes()
    cut = tmp_path / "cut" / "LiftBarrier-rf.h5"
    cut.parent.mkdir()
    cut.write_bytes(data[: len(data) // 3])
    p = mango("convert", cut, "--out", tmp_path / "o1")
    assert p.returncode == 1 and str(cut) in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not (tmp_path / "o1").exists()
    garbage = tmp_path / "junk.h5"
    garbage.write_bytes(b"not hdf5 at all" * 100)
    with pytest.raises(MangoError, match="not a readable HDF5 file"):
        convert([garbage], tmp_path / "o2")
    paths = helpers.robofactory_zarr(tmp_path / "z", [3, 3])
    with pytest.raises(MangoError, match="give every agent's file of one task once"):
        convert(paths[1:], tmp_path / "o3")
    other = helpers.robofactory_zarr(tmp_path / "z2", [2, 4])
    with pytest.raises(MangoError, match="differ from"):
        convert([paths[0], other[1]], tmp_path / "o4")
    odd = tmp_path / "z" / "something.zarr"
    odd.mkdir()
    with pytest.raises(MangoError, match="not named like RoboFactory's per-agent zarr"):
        convert([odd], tmp_path / "o5")
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 6))


@pytest.fixture(scope="module")
def manipulation_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("manip")
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [12, 15, 10, 14], height=24, width=32)
    out = root / "ds"
    convert_entities([str(src)], out, EntityOptions(image_size=16, workers=1, goal_stages=GoalStages.parse("success")))
    return out


IMAGE_ALGOS = ["gcmbc", "icrl", "ihiql", "igcivl", "hiql-ctde", "gcivl-ctde"]
SMALL = {"hidden": "32,32"}


@pytest.mark.parametrize("algo", IMAGE_ALGOS)
def test_learners_fit_on_images_and_resume_exactly(algo, manipulation_ds, tmp_path):
    import torch

    import mango_learn

    kw = dict(sets=SMALL, batch_size=16, log_every=2, checkpoint_every=3, seed=2)
    straight = mango_learn.fit(algo, str(manipulation_ds), tmp_path / "a", steps=5, **kw)
    assert straight.agent.encoder is not None and straight.sampler.dims.image_size == 16
    mango_learn.fit(algo, str(manipulation_ds), tmp_path / "b", steps=3, **kw)
    resumed = mango_learn.fit(algo, "", tmp_path / "b", steps=5, resume_run=True)
    a, b = straight.agent.state_dict(), resumed.agent.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(k.startswith("encoder.") for k in a)
    lines = [json.loads(x) for x in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(v) for x in lines for v in x.values())
    policy = mango_learn.load_policy(tmp_path / "a")
    ds = mango_data.open(str(manipulation_ds))
    obs = [ds.array(f"data/agents/{k}/obs")[:4] for k in range(2)]
    gi = ds.array("data/goal_index")[:4]
    goals = [ds.array(f"data/agents/{k}/obs")[gi] for k in range(2)]
    images = np.stack([ds.array(f"data/agents/{k}/image")[:4] for k in range(2)])
    goal_images = np.stack([ds.array(f"data/agents/{k}/image")[gi] for k in range(2)])
    joint = policy.act(obs, goals, images, goal_images)
    assert joint.shape == (4, 16) and np.abs(joint).max() <= 1.0
    other = policy.act(obs, goals, images[:, ::-1].copy(), goal_images)
    assert not np.array_equal(joint, other)  # the images matter
    with pytest.raises(MangoError, match="give obs_image and goal_image"):
        policy.act(obs, goals)


def test_gcmbc_encodes_only_the_images_its_loss_reads(manipulation_ds, tmp_path):
    """GCMBC's loss reads the observation and the actor goal: only their images go through the encoder (half the
    encoder's work of encoding every view), and the loss is the one every view's encoding gives."""
    import torch

    import mango_learn
    from mango_learn.agents.base import Agent

    run = mango_learn.fit("gcmbc", str(manipulation_ds), tmp_path / "run", steps=1, batch_size=8, sets=SMALL)
    agent, batch = run.agent, run.sampler.sample(8, hierarchical=False)
    seen = []
    agent.encoder.register_forward_hook(lambda module, args, out: seen.append(args[0].shape[1]))
    encoded = agent.encode(batch)
    assert seen == [2 * 8]  # one pass over the two views' images of every agent
    features = agent.dims.image_features
    assert encoded.obs.shape[-1] == encoded.actor_goal.shape[-1] == batch.obs.shape[-1] + features
    assert encoded.next_obs.shape == batch.next_obs.shape and encoded.value_goal.shape == batch.value_goal.shape
    loss, _ = agent.actor_loss(encoded)
    agent.image_views = Agent.image_views  # every view, as before
    every = agent.encode(batch)
    assert seen[-1] == 4 * 8 and every.next_obs.shape[-1] == batch.next_obs.shape[-1] + features
    torch.testing.assert_close(loss, agent.actor_loss(every)[0])


@pytest.mark.parametrize("algo", IMAGE_ALGOS)
def test_the_views_an_agent_does_not_encode_are_not_read_by_its_losses(algo, manipulation_ds, tmp_path):
    """``Agent.image_views`` leaves a view's images unencoded only where no loss reads that view: with those views'
    observations made NaN, every loss is still finite."""
    import dataclasses

    import torch

    import mango_learn
    from mango_learn.agents.base import Agent

    run = mango_learn.fit(algo, str(manipulation_ds), tmp_path / "run", steps=1, batch_size=8, sets=SMALL)
    agent = run.agent
    batch = run.sampler.sample(8, hierarchical=agent.hierarchical, global_views=agent.global_views)
    skipped = [v for v in Agent.image_views if v not in agent.image_views and getattr(batch, v) is not None]
    assert (algo in ("ihiql", "igcivl")) == (not skipped)  # the others leave some views out
    poisoned = dataclasses.replace(batch, **{v: torch.full_like(getattr(batch, v), float("nan")) for v in skipped})
    poisoned = dataclasses.replace(poisoned, images=dataclasses.replace(
        batch.images, **{v: torch.zeros_like(getattr(batch.images, v)) for v in skipped}))  # fmt: skip
    for _, loss, info in agent.updates(agent.encode(poisoned)):
        assert torch.isfinite(loss), (algo, info)


def test_offline_marl_baselines_refuse_images_but_train_on_proprioception(manipulation_ds, tmp_path):
    import mango_learn

    with pytest.raises(MangoError, match="does not learn from images"):
        mango_learn.fit("gcomiga", str(manipulation_ds), tmp_path / "a", steps=2, sets=SMALL, batch_size=16)
    run = mango_learn.fit("gcomar", str(manipulation_ds), tmp_path / "b", steps=2, batch_size=16,
                          sets={**SMALL, "images": "false"})  # fmt: skip
    assert run.agent.encoder is None and run.step == 2


def test_parallel_gzip_decoding_equals_hdf5s(tmp_path):
    from mango_data.sources.maniskill import decode_gzip_chunks

    frames = np.random.default_rng(0).integers(0, 256, (7, 24, 32, 3), dtype=np.uint8)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        f.create_dataset("gz", data=frames, compression="gzip", compression_opts=5, chunks=(3, 24, 16, 3))
        f.create_dataset("shuffled", data=frames, compression="gzip", shuffle=True)
        f.create_dataset("plain", data=frames)
    with h5py.File(tmp_path / "f.h5") as f:
        np.testing.assert_array_equal(decode_gzip_chunks(f["gz"]), frames)  # edge chunks included
        assert decode_gzip_chunks(f["shuffled"]) is None and decode_gzip_chunks(f["plain"]) is None


def test_an_image_policy_asks_for_images(manipulation_ds, tmp_path):
    import mango_learn

    mango_learn.fit("gcmbc", str(manipulation_ds), tmp_path / "run", steps=1, batch_size=8, sets=SMALL)
    policy = mango_learn.load_policy(tmp_path / "run")
    ds = mango_data.open(str(manipulation_ds))
    with pytest.raises(MangoError, match="give obs_image and goal_image"):
        policy.act_from_state(ds.array("data/state")[:2], ds.array("data/goal")[:2])


def _rows_of(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The dataset row of each of ``rows`` (each a row of ``table``, whose rows are distinct)."""
    match = (rows[:, None, :] == table[None, :, :]).all(-1)
    assert (match.sum(1) == 1).all()
    return match.argmax(1)


def test_a_centralized_critics_batch_carries_the_global_camera_at_its_global_views(manipulation_ds):
    import torch

    from mango_learn.sampler import Sampler, SamplerConfig

    ds = mango_data.open(str(manipulation_ds))
    state, camera = ds.array("data/state"), ds.array("data/images/head_camera_global")
    sampler = Sampler(ds, SamplerConfig(), torch.device("cpu"), seed=0, global_views=True)
    assert sampler.global_cameras == ["head_camera_global"] and sampler.dims.global_cameras == 1
    assert sampler.dims.state_input_dim == sampler.dims.state_dim + sampler.dims.image_features
    batch = sampler.sample(32, hierarchical=True, global_views=True)
    g = batch.global_images
    views = {"state": g.obs, "next_state": g.next_obs, "value_goal_state": g.value_goal,
             "actor_goal_state": g.actor_goal, "low_goal_state": g.low_goal, "high_target_state": g.high_target}
    for name, images in views.items():
        assert images.shape == (1, 32, 16, 16, 3) and images.dtype == torch.uint8
        rows = _rows_of(state, getattr(batch, name).numpy())
        np.testing.assert_array_equal(images[0].numpy(), camera[rows], err_msg=name)
    # Decentralized batches, and --set global_images=false, carry no global camera (and it is not even loaded).
    assert Sampler(ds, SamplerConfig(), torch.device("cpu"), seed=0).global_image_table is None
    off = Sampler(ds, SamplerConfig(global_images=False), torch.device("cpu"), seed=0, global_views=True)
    assert off.sample(8, True, True).global_images is None and off.dims.global_cameras == 0
    no_images = Sampler(ds, SamplerConfig(images=False), torch.device("cpu"), seed=0, global_views=True)
    assert no_images.global_cameras == [] and no_images.dims.state_input_dim == no_images.dims.state_dim


@pytest.mark.parametrize("algo", ["hiql-ctde", "gcivl-ctde"])
def test_centralized_critics_learn_from_the_global_camera(algo, manipulation_ds, tmp_path):
    import mango_learn

    kw = dict(sets=SMALL, batch_size=16, seed=3)
    run = mango_learn.fit(algo, str(manipulation_ds), tmp_path / "a", steps=3, **kw)
    assert run.agent.global_encoder is not None and run.agent.global_encoder.members == 1
    record = json.loads((tmp_path / "a" / "config.json").read_text())["dataset"]
    assert record["global_cameras"] == ["head_camera_global"]
    # The value sees the global camera: the same batch with other global frames gives other values, and the
    # value loss trains the global encoder.
    batch = run.sampler.sample(16, run.agent.hierarchical, True)
    value = run.agent.value_loss(run.agent.encode(batch))[1]["v_mean"]
    flipped = run.agent.value_loss(run.agent.encode(_with_flipped_global(batch)))[1]["v_mean"]
    assert value != flipped
    loss, _ = run.agent.value_loss(run.agent.encode(batch))
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in run.agent.global_encoder.parameters())
    # Acting does not: the policy loads (the critic's encoder with it) and acts from the agents' own cameras.
    policy = mango_learn.load_policy(tmp_path / "a")
    assert policy.agent.global_encoder is not None
    ds = mango_data.open(str(manipulation_ds))
    obs = [ds.array(f"data/agents/{k}/obs")[:4] for k in range(2)]
    images = np.stack([ds.array(f"data/agents/{k}/image")[:4] for k in range(2)])
    assert policy.act(obs, obs, images, images).shape == (4, 16)
    # Off with --set global_images=false, as before the critic could see it.
    off = mango_learn.fit(algo, str(manipulation_ds), tmp_path / "b", steps=2,
                          **{**kw, "sets": {**SMALL, "global_images": "false"}})  # fmt: skip
    assert any(k.startswith("global_encoder.") for k in run.agent.state_dict())
    assert off.agent.global_encoder is None and not any(k.startswith("global_encoder.") for k in off.agent.state_dict())
    assert json.loads((tmp_path / "b" / "config.json").read_text())["dataset"]["global_cameras"] == []


def _with_flipped_global(batch):
    from dataclasses import replace

    g = batch.global_images
    flipped = replace(g, **{k: v.flip(-2) for k, v in vars(g).items() if v is not None})
    return replace(batch, global_images=flipped)


def test_a_run_from_before_global_cameras_and_action_scaling_resumes_as_it_was(manipulation_ds, tmp_path):
    import mango_learn

    run = tmp_path / "run"
    mango_learn.fit("gcivl-ctde", str(manipulation_ds), run, steps=2, batch_size=8, checkpoint_every=2,
                    sets={**SMALL, "global_images": "false"})  # fmt: skip
    config = json.loads((run / "config.json").read_text())
    del config["sampler"]["global_images"], config["dataset"]["global_cameras"]  # as such a run's config was
    del config["sampler"]["action_scaling"], config["dataset"]["action_scale"]
    (run / "config.json").write_text(json.dumps(config))
    resumed = mango_learn.fit("gcivl-ctde", "", run, steps=4, resume_run=True)
    assert resumed.step == 4 and resumed.agent.global_encoder is None
    assert resumed.config.sampler.action_scaling == "none"
    assert mango_learn.load_policy(run).agent.global_encoder is None


def test_global_cameras_in_a_decentralized_runs_config_are_refused(manipulation_ds, tmp_path):
    import mango_learn

    run = tmp_path / "run"
    mango_learn.fit("ihiql", str(manipulation_ds), run, steps=1, batch_size=8, sets=SMALL)
    config = json.loads((run / "config.json").read_text())
    assert config["dataset"]["global_cameras"] == []
    config["dataset"]["global_cameras"] = ["head_camera_global"]
    (run / "config.json").write_text(json.dumps(config))
    with pytest.raises(MangoError, match="only a centralized critic of an image run sees global cameras"):
        mango_learn.load_policy(run)


def test_joint_position_targets_are_learned_in_unit_range_and_acted_in_theirs(tmp_path):
    """Actions outside [-1, 1] (pd_joint_pos targets) are learned mapped to [-1, 1] by their range in the dataset
    and mapped back when acting, so actors clamped to [-1, 1] still reach every target; data already within
    [-1, 1] (OGBench's) is learned as it is."""
    import torch

    import mango_learn
    from mango_learn.batch import ActionScale
    from mango_learn.sampler import Sampler, SamplerConfig

    src = helpers.maniskill_h5(tmp_path / "LiftBarrier-rf.h5", [12, 15, 10], height=24, width=32, joint_targets=True)
    convert_entities([str(src)], tmp_path / "ds", EntityOptions(image_size=0, workers=1))
    ds = mango_data.open(str(tmp_path / "ds"))
    action = ds.array("data/action")
    assert np.abs(action).max() > 2.5
    scale = ActionScale.of(action)
    lo, hi = action.min(0), action.max(0)
    np.testing.assert_allclose(scale.mid, (hi.astype(np.float64) + lo) / 2)
    np.testing.assert_allclose(scale.half, (hi.astype(np.float64) - lo) / 2)
    assert ActionScale.of(np.clip(action, -1, 1)) is None
    const = np.concatenate([action, np.full((len(action), 1), 2.0, np.float32)], axis=1)
    assert ActionScale.of(const).half[-1] == 1.0 and ActionScale.of(const).mid[-1] == 2.0
    sampler = Sampler(ds, SamplerConfig(), torch.device("cpu"), seed=0)
    batch = sampler.sample(64)
    learned = batch.joint_action.numpy()
    assert learned.min() >= -1 - 1e-6 and learned.max() <= 1 + 1e-6
    rows = _rows_of((action - np.array(scale.mid, np.float32)) / np.array(scale.half, np.float32), learned)
    np.testing.assert_allclose(scale.applied(batch.joint_action.double()).numpy(), action[rows], atol=1e-5)
    assert Sampler(ds, SamplerConfig(action_scaling="none"), torch.device("cpu"), seed=0).action_scale is None

    mango_learn.fit("gcmbc", str(tmp_path / "ds"), tmp_path / "run", steps=2, batch_size=16, sets=SMALL)
    record = json.loads((tmp_path / "run" / "config.json").read_text())["dataset"]
    assert record["action_scale"] == scale.to_json()
    policy = mango_learn.load_policy(tmp_path / "run")
    obs = [ds.array(f"data/agents/{k}/obs")[:5] for k in range(2)]
    joint = policy.act(obs, obs)
    with torch.no_grad():
        raw = policy.layout.joint_action(policy.agent.act_on(*(torch.as_tensor(np.stack(obs)),) * 2)).numpy()
    np.testing.assert_allclose(joint, raw * np.array(scale.half) + np.array(scale.mid), rtol=1e-5, atol=1e-5)
    assert (joint >= lo - 1e-5).all() and (joint <= hi + 1e-5).all()
    off = mango_learn.fit("gcmbc", str(tmp_path / "ds"), tmp_path / "raw", steps=1, batch_size=16,
                          sets={**SMALL, "action_scaling": "none"})  # fmt: skip
    assert off.sampler.action_scale is None and mango_learn.load_policy(tmp_path / "raw").action_scale is None
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    config["dataset"]["action_scale"]["half"][0] = 0.0
    (tmp_path / "run" / "config.json").write_text(json.dumps(config))
    with pytest.raises(MangoError, match=r"config\.json: dataset\.action_scale is not \{mid, half\}: 16 finite"):
        mango_learn.load_policy(tmp_path / "run")
