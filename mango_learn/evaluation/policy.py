"""Acting with a trained run: each agent's local observation and local goal in, the joint action out."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from mango_data import numbers
from mango_data.errors import MangoError
from mango_learn.agents.base import Agent
from mango_learn.batch import ActionScale, AgentLayout
from mango_learn.config import get_agent_class, saved_config
from mango_learn.run_files import CHECKPOINT, CONFIG, load_checkpoint, read_config, run_dir


class Policy:
    """Decentralized execution: agent i sees only (o_i, g_i); the agents' actions are assembled in actuator order."""

    def __init__(self, agent: Agent, layout: AgentLayout, config: dict, step: int | None = None,
                 action_scale: ActionScale | None = None) -> None:  # fmt: skip
        self.step = step  # the training step of the checkpoint it was loaded from
        self.agent = agent.eval()
        self.layout = layout
        self.config = config
        self.device = layout.obs_index.device
        self.action_scale = action_scale  # how the actors' [-1, 1] maps to the dataset's actions (None: as is)

    @property
    def n_agents(self) -> int:
        return self.layout.dims.n_agents

    @property
    def state_dim(self) -> int:
        return self.layout.dims.state_dim

    @torch.no_grad()
    def act(
        self,
        obs: list[np.ndarray] | np.ndarray,
        goal: list[np.ndarray] | np.ndarray,
        obs_image: np.ndarray | None = None,
        goal_image: np.ndarray | None = None,
    ) -> np.ndarray:
        """Joint actions [B, A] (float32: in [-1, 1], or in the dataset's range for a run that learned its actions
        scaled, ``SamplerConfig.action_scaling``) from per-agent local observations and goals: a list of N arrays
        [B, D_i] (or [D_i] for one step), or one array [N, B, Do]; a policy trained on camera images also takes each
        agent's current and goal image, uint8 [N, B, S, S, 3] (or [N, S, S, 3] for one step)."""
        o, single = self._stack(obs, "obs")
        g, _ = self._stack(goal, "goal")
        joint = self.layout.joint_action(self.agent.act_on(o, g, *self._images(obs_image, goal_image, single)))
        out = self._applied(joint)
        return out[0] if single else out

    @torch.no_grad()
    def act_from_state(self, state: np.ndarray, goal_state: np.ndarray) -> np.ndarray:
        """Joint actions from global states and goals [B, D], each agent given only its projection."""
        s = torch.as_tensor(np.atleast_2d(state), dtype=torch.float32, device=self.device)
        g = torch.as_tensor(np.atleast_2d(goal_state), dtype=torch.float32, device=self.device)
        joint = self.layout.joint_action(self.agent.act_on(self.layout.local(s), self.layout.local(g)))
        out = self._applied(joint)
        return out[0] if np.ndim(state) == 1 else out

    def _applied(self, joint: torch.Tensor) -> np.ndarray:
        """The actors' joint actions [B, A] as the env takes them (float32)."""
        if self.action_scale is not None:
            joint = self.action_scale.applied(joint)
        return joint.cpu().numpy().astype(np.float32)

    def _images(self, obs_image: np.ndarray | None, goal_image: np.ndarray | None, single: bool) -> tuple:
        if obs_image is None or goal_image is None:
            return None, None
        out = []
        for x in (obs_image, goal_image):
            t = torch.as_tensor(np.asarray(x, dtype=np.uint8), device=self.device)
            out.append(t[:, None] if single else t)
        return tuple(out)

    def _stack(self, x: list[np.ndarray] | np.ndarray, what: str) -> tuple[torch.Tensor, bool]:
        n, do = self.n_agents, self.layout.dims.obs_dim
        if isinstance(x, np.ndarray) and x.ndim == 3:
            t = torch.as_tensor(x, dtype=torch.float32, device=self.device)
            return t, False
        if len(x) != n:
            raise MangoError(f"policy {what}: expected {n} agents' arrays, got {len(x)}")
        single = np.ndim(x[0]) == 1
        parts = []
        for k, a in enumerate(x):
            a = np.atleast_2d(np.asarray(a, dtype=np.float32))
            want = int((self.layout.obs_index[k] < self.layout.dims.state_dim).sum())
            if a.shape[1] != want:
                raise MangoError(f"policy {what}: agent {k} has {a.shape[1]} columns, expected {want}")
            parts.append(np.pad(a, ((0, 0), (0, do - a.shape[1]))))
        return torch.as_tensor(np.stack(parts), device=self.device), single


def load_policy(run: str | Path, device: str | torch.device = "cpu", checkpoint: str | Path | None = None) -> Policy:
    """The trained policy of a run directory, ready to act (``Policy.act``, ``Policy.act_from_state``).

    Args:
        run: the run directory ``mango_learn.fit`` (or ``mango-learn fit``) wrote.
        device: where the networks run: "cpu", "cuda", "cuda:N", "auto" (CUDA when available) or a
            ``torch.device``.
        checkpoint: a checkpoint file to load instead of the run's latest (``run/checkpoint.pt``), e.g. one of
            ``run/checkpoints/step-N.pt``.

    A missing run, a damaged ``config.json`` or checkpoint, or a device that is not there is a one-line
    ``MangoError`` naming the file or the argument."""
    run = run_dir(run, "run")
    dev = _device(device)
    config = read_config(run)
    algo, cfg, record = saved_config(run, config)
    path = Path(checkpoint) if checkpoint else run / CHECKPOINT
    agent_cls = get_agent_class(algo)
    image_size = _image_size(record, run)
    global_cameras = _global_cameras(record, run, image_size, agent_cls.global_views)
    layout = AgentLayout.of(*_layout_record(record, str(run / CONFIG)), dev, image_size, global_cameras)
    agent = agent_cls(cfg.agent, layout.dims).to(dev)
    state = load_checkpoint(path, dev, ("step", "agent"))
    try:
        agent.load_state_dict(state["agent"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        raise MangoError(f"{path}: does not fit the run's {algo} networks ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0][:200] if str(exc) else ''})") from None  # fmt: skip
    scale = ActionScale.from_json(record.get("action_scale"), layout.dims.joint_action_dim, str(run / CONFIG))
    return Policy(agent, layout, config, step=numbers.integer(state["step"], f"{path}: step", 0), action_scale=scale)


def _device(device: object) -> torch.device:
    """``device`` as a torch.device that is there (a MangoError naming the argument otherwise)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not isinstance(device, str | torch.device):
        raise MangoError(f"device: expected 'cpu', 'cuda', 'cuda:N', 'auto' or a torch.device, got {device!r}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise MangoError(f"device: {device!r} is not a torch device; expected cpu, cuda, cuda:N or auto") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise MangoError(f"device={str(device)!r}: no CUDA device is available (torch.cuda.is_available() is false)")
    if dev.type not in ("cpu", "cuda"):
        raise MangoError(f"device={str(device)!r}: expected a cpu or cuda device")
    return dev


def _layout_record(record: dict, where: str) -> tuple[list[dict], int, int]:
    """The agents, state width and joint action width a run's ``config.json`` records, checked."""
    state_dim = record.get("state_dim")
    joint = record.get("joint_action_dim")
    agents = record.get("agents")
    numbers.count(state_dim, f"{where}: dataset.state_dim")
    numbers.count(joint, f"{where}: dataset.joint_action_dim")
    if not (isinstance(agents, list) and agents):
        raise MangoError(f"{where}: dataset.agents is not a non-empty list")
    for k, a in enumerate(agents):
        for key, width in (("obs_columns", state_dim), ("action_columns", joint)):
            cols = a.get(key) if isinstance(a, dict) else None
            if not (isinstance(cols, list) and cols):
                raise MangoError(f"{where}: dataset.agents[{k}].{key} is not a non-empty list")
            for c in cols:
                numbers.integer(c, f"{where}: dataset.agents[{k}].{key}", 0, width - 1)
    return agents, state_dim, joint


def _image_size(record: dict, run: Path) -> int:
    return numbers.integer(record.get("image_size", 0) or 0, f"{run / CONFIG}: dataset.image_size", 0, 1 << 12)


def _global_cameras(record: dict, run: Path, image_size: int, centralized: bool) -> int:
    """How many global cameras the run's centralized critic saw (none in runs made before they could)."""
    cameras = record.get("global_cameras", [])
    if not (isinstance(cameras, list) and all(isinstance(c, str) and c for c in cameras)):
        raise MangoError(f"{run / CONFIG}: dataset.global_cameras is not a list of camera names")
    if cameras and not (image_size and centralized):
        raise MangoError(f"{run / CONFIG}: dataset.global_cameras is set, but only a centralized critic of an image "
                         "run sees global cameras")  # fmt: skip
    return len(cameras)
