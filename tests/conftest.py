import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["MANGO_OFFLINE"] = "1"  # nothing downloads at test time

import pytest

from tests import helpers


@pytest.fixture(scope="session")
def sim_root(tmp_path_factory):
    return tmp_path_factory.mktemp("sim")


@pytest.fixture(scope="session")
def antmaze_npz(sim_root):
    """6 episodes x 61 rows of antmaze-medium from the OGBench simulator."""
    return helpers.simulated_npz(sim_root)


@pytest.fixture(scope="session")
def antsoccer_npz(sim_root):
    """4 episodes x 51 rows of antsoccer-arena from the OGBench simulator."""
    return helpers.simulated_npz(sim_root, "antsoccer-arena-navigate-v0", episodes=4, episode_rows=51)


@pytest.fixture(autouse=True)
def _hermetic_home(tmp_path, monkeypatch):
    """Point HOME (and so ~/.ogbench/data) at the test's tmp_path."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))


def _converted(sim_root, source, factorization):
    from mango_data.convert.joint import ConvertOptions, convert

    out = sim_root / f"antmaze-{factorization}"
    if not out.exists():
        convert(source, out, ConvertOptions(factorization))
    return out


@pytest.fixture(scope="session")
def antmaze_2x4(sim_root, antmaze_npz):
    """The simulated antmaze file converted under 2x4 (shared: do not modify)."""
    return _converted(sim_root, antmaze_npz, "2x4")


@pytest.fixture(scope="session")
def antmaze_4x2(sim_root, antmaze_npz):
    """The simulated antmaze file converted under 4x2 (shared: do not modify)."""
    return _converted(sim_root, antmaze_npz, "4x2")


@pytest.fixture(scope="session")
def local_ray():
    """One local Ray with 2 CPUs for the whole session (Ray does not reliably start twice in one process)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"MUJOCO_GL": "egl", "MANGO_OFFLINE": "1"}})  # fmt: skip
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def pointmaze_2x1(sim_root):
    """4 episodes x 201 rows of PointMaze (the example's oracle), converted under 2x1."""
    from mango_data.convert.joint import ConvertOptions, convert

    src = helpers.simulated_npz(sim_root, "pointmaze-medium-navigate-v0", episodes=4, episode_rows=201)
    out = sim_root / "pointmaze-2x1"
    if not out.exists():
        convert(src, out, ConvertOptions("2x1"))
    return out
