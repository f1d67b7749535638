"""Scripted two-arm demonstrators for ``MangoLiftBarrier-v1``, ``MangoPlaceFood-v1`` and ManiSkill's
``TwoRobotStackCube-v1`` (made with ``robot_uids=("panda", "panda")``), all in ``control_mode="pd_joint_pos"``.

``PLANNERS[env_id](env)`` is called on the (wrapped) env right after ``env.reset(seed=...)``. It is a generator that
yields one action dict ``{uid: np.float32 array (8,)}`` per control step (7 absolute arm joint targets and the
gripper command in [-1, 1], open = 1, closed = -1, as RoboFactory's pd_joint_pos actions); the caller steps the env
with each action before asking for the next, and the planner reads the live env state (object poses) between phases.
It returns when its plan is done. It uses no random numbers: the plan is a function of the env state.

The controller (:class:`TwoArmController`) is an end-effector script, not a motion planner: each phase moves some
arms' TCPs along straight lines (positions with a smoothstep profile, orientations slerped) to target poses over a
fixed number of steps, solving inverse kinematics at every step with SAPIEN's Pinocchio model of that robot
(warm-started from the previous joint target, in the robot's base frame), and commands the joint solution; arms
without a target hold their last joint target. Grippers are set to open (1) or closed (-1) and held for a few steps.
No mplib, no collision checking: the plans keep the two arms apart by construction.

- LiftBarrier: each arm moves above the barrier handle on its side, descends, closes, and both lift the barrier
  0.2 m together (its origin then sits about 0.2 m above the table; success is > 0.15 m). 100 steps.
- PlaceFood: panda-1 grasps the lid's knob, lifts the lid 0.25 m, then carries it 0.25 m back towards its base; at
  the same time panda-0 grasps the food and lifts it, then carries it over the pot (gripper pitched 25° forward: the
  pot's centre is 0.8 m from panda-0's base, beyond a top-down reach), lowers it to 0.1 m above the rim and lets go.
  160 steps.
- TwoRobotStackCube: panda-0 picks the blue cube A and lifts it back out of the way while panda-1 picks the green
  cube B (gripper pitched 30° towards the goal, which is 0.85 m from its base) and places it 0.025 m short of the
  goal's centre; panda-1 lets go and retreats, then panda-0 stacks A on B (re-aimed from B's measured position), lets
  go and rises. 91 steps (the env's own limit is 100).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

Action = dict[str, np.ndarray]
OPEN, CLOSED = 1.0, -1.0
DOWN = np.array([0.0, 0.0, -1.0])


def _quat_to_mat(q: Sequence[float]) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _mat_to_quat(m: np.ndarray) -> np.ndarray:
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q)


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    a = math.acos(d)
    return (math.sin((1 - t) * a) * q0 + math.sin(t * a) * q1) / math.sin(a)


def _smoothstep(t: float) -> float:
    return t * t * (3 - 2 * t)


def gripper_rotation(closing: Sequence[float], pitch: float = 0.0) -> np.ndarray:
    """A TCP rotation (3×3, world) whose fingers close along the horizontal ``closing`` axis (TCP y) and whose
    approach axis (TCP z) points down, turned by ``pitch`` radians about the closing axis: a positive pitch tilts the
    approach towards ``closing × DOWN`` (:func:`_pitch_sign` picks the sign for a wanted direction)."""
    y = np.asarray(closing, dtype=np.float64)
    y = y - y[2] * np.array([0.0, 0.0, 1.0])
    y /= np.linalg.norm(y)
    forward = np.cross(y, DOWN)  # horizontal, perpendicular to the closing axis
    z = math.cos(pitch) * DOWN + math.sin(pitch) * forward
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def _pitch_sign(closing: np.ndarray, toward_y: float) -> float:
    """The sign of the pitch that tilts the approach axis towards world ``+y * toward_y``, for ``closing``."""
    forward = np.cross(closing, DOWN)
    return 1.0 if float(forward[1]) * toward_y >= 0 else -1.0


class Pose:
    """A world pose: position (3,) and rotation matrix (3, 3)."""

    __slots__ = ("p", "r")

    def __init__(self, p: Sequence[float], r: np.ndarray) -> None:
        self.p = np.asarray(p, dtype=np.float64)
        self.r = np.asarray(r, dtype=np.float64)

    def moved(self, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> Pose:
        return Pose(self.p + np.array([dx, dy, dz]), self.r)


def actor_pose(actor: Any) -> Pose:
    """A ManiSkill actor's pose (env 0) as a :class:`Pose`."""
    raw = actor.pose.raw_pose[0].detach().cpu().numpy().astype(np.float64)
    return Pose(raw[:3], _quat_to_mat(raw[3:]))


class _Arm:
    """One Panda's kinematics: Pinocchio IK/FK of its TCP in its base frame, joint limits, joint targets."""

    def __init__(self, agent: Any) -> None:
        import sapien

        self._sapien = sapien
        art = agent.robot._objs[0]
        self.model = art.create_pinocchio_model()
        names = [link.name for link in art.links]
        self.tcp = next(i for i, n in enumerate(names) if n.endswith(agent.ee_link_name))
        self.dof = len(art.qpos)
        self.mask = np.zeros(self.dof, dtype=np.int32)
        self.mask[:7] = 1
        limits = np.asarray(art.qlimits, dtype=np.float64).reshape(-1, 2)
        self.low, self.high = limits[:7, 0], limits[:7, 1]
        self.base = agent.robot.pose.sp
        self.q = np.asarray(art.qpos, dtype=np.float64).copy()  # the commanded joint target (all dofs)
        self.home = self.q.copy()
        self.pose = self.fk(self.q)  # the commanded TCP pose
        self.grip = OPEN

    def fk(self, q: np.ndarray) -> Pose:
        self.model.compute_forward_kinematics(q)
        local = self.model.get_link_pose(self.tcp)
        world = self.base * local
        return Pose(world.p, _quat_to_mat(world.q))

    def ik(self, target: Pose) -> np.ndarray:
        """Joint targets reaching ``target``: solved from the current joint target, and again from the reset pose
        when that does not converge (near the stretched-elbow limit the warm start can stall); the better one."""
        local = self.base.inv() * self._sapien.Pose(target.p, _mat_to_quat(target.r))
        best, best_err = self.q, math.inf
        for seed in (self.q, self.home):
            q, ok, err = self.model.compute_inverse_kinematics(
                self.tcp, local, initial_qpos=seed, active_qmask=self.mask, max_iterations=100
            )
            q = np.asarray(q, dtype=np.float64).copy()
            q[:7] = np.clip(q[:7], self.low, self.high)
            e = float(np.linalg.norm(err))
            if e < best_err:
                best, best_err = q, e
            if ok:
                break
        return best

    def action(self) -> np.ndarray:
        return np.concatenate([self.q[:7], [self.grip]]).astype(np.float32)


class TwoArmController:
    """Scripted TCP control of a multi-Panda ManiSkill env in ``pd_joint_pos``; every method is a generator of
    action dicts, one per control step."""

    def __init__(self, env: Any) -> None:
        self.env = env.unwrapped
        agents = self.env.agent.agents
        self.uids = list(self.env.agent.agents_dict.keys())
        self.arms = [_Arm(a) for a in agents]

    def action(self) -> Action:
        return {uid: arm.action() for uid, arm in zip(self.uids, self.arms, strict=True)}

    def tcp(self, i: int) -> Pose:
        """Arm i's commanded TCP pose."""
        return self.arms[i].pose

    def closing_axis(self, i: int, axis: Sequence[float]) -> np.ndarray:
        """``axis`` or ``-axis``, whichever is nearer arm i's current closing axis (the smaller wrist turn)."""
        a = np.asarray(axis, dtype=np.float64)
        return a if float(np.dot(a, self.arms[i].pose.r[:, 1])) >= 0 else -a

    def move(self, goals: dict[int, Pose], steps: int) -> Iterator[Action]:
        """Move each arm in ``goals`` from its commanded TCP pose to its goal in a straight line over ``steps``."""
        starts = {i: self.arms[i].pose for i in goals}
        q0 = {i: _mat_to_quat(starts[i].r) for i in goals}
        q1 = {i: _mat_to_quat(g.r) for i, g in goals.items()}
        for k in range(1, steps + 1):
            s = _smoothstep(k / steps)
            for i, goal in goals.items():
                arm = self.arms[i]
                p = starts[i].p + s * (goal.p - starts[i].p)
                target = Pose(p, _quat_to_mat(_slerp(q0[i], q1[i], s)))
                arm.q = arm.ik(target)
                arm.pose = target
            yield self.action()

    def gripper(self, values: dict[int, float], steps: int) -> Iterator[Action]:
        """Set the gripper commands of some arms and hold everything for ``steps``."""
        for i, v in values.items():
            self.arms[i].grip = float(v)
        yield from self.hold(steps)

    def hold(self, steps: int) -> Iterator[Action]:
        for _ in range(steps):
            yield self.action()


# ---------------------------------------------------------------------------------------------------------------
# MangoLiftBarrier-v1


def plan_lift_barrier(env: Any) -> Iterator[Action]:
    from mango_data.sim import maniskill_tasks as tasks

    ctl = TwoArmController(env)
    u = ctl.env
    barrier = actor_pose(u.barrier)
    handle_z = tasks.BARRIER_BOTTOM + 2 * tasks.BARRIER_BEAM_HALF[2] + 2 * tasks.BARRIER_HANDLE_HALF[2] - 0.025
    handles = [barrier.p + barrier.r @ np.array([s * tasks.BARRIER_HANDLE_X, 0.0, handle_z]) for s in (-1.0, 1.0)]
    goals = {}
    for i, arm in enumerate(ctl.arms):
        handle = min(handles, key=lambda h, arm=arm: float(np.linalg.norm(h[:2] - np.asarray(arm.base.p)[:2])))
        goals[i] = Pose(handle, gripper_rotation(ctl.closing_axis(i, barrier.r[:, 1])))
    yield from ctl.move({i: g.moved(dz=0.08) for i, g in goals.items()}, 30)
    yield from ctl.move(goals, 15)
    yield from ctl.hold(2)
    yield from ctl.gripper({0: CLOSED, 1: CLOSED}, 8)
    yield from ctl.move({i: g.moved(dz=0.2) for i, g in goals.items()}, 35)
    yield from ctl.hold(10)


# ---------------------------------------------------------------------------------------------------------------
# MangoPlaceFood-v1


def plan_place_food(env: Any) -> Iterator[Action]:
    from mango_data.sim import maniskill_tasks as tasks

    ctl = TwoArmController(env)
    u = ctl.env
    pot, lid, food = actor_pose(u.pot), actor_pose(u.lid), actor_pose(u.food)
    knob_top = 2 * tasks.LID_HALF_THICKNESS + 2 * tasks.LID_KNOB_HALF[2]
    knob = Pose(lid.p + np.array([0.0, 0.0, knob_top - 0.02]), gripper_rotation(ctl.closing_axis(1, [1.0, 0, 0])))
    grasp = Pose(food.p + np.array([0.0, 0.0, 0.005]), gripper_rotation(ctl.closing_axis(0, food.r[:, 1])))
    away = np.sign(float(ctl.arms[1].base.p[1]) - pot.p[1])  # towards panda-1's base
    yield from ctl.move({0: grasp.moved(dz=0.1), 1: knob.moved(dz=0.08)}, 30)
    yield from ctl.move({0: grasp, 1: knob}, 15)
    yield from ctl.hold(2)
    yield from ctl.gripper({0: CLOSED, 1: CLOSED}, 8)
    yield from ctl.move({0: grasp.moved(dz=0.15), 1: knob.moved(dz=0.25)}, 25)
    lid_away = knob.moved(dy=0.25 * away, dz=0.2)
    # The pot's centre is 0.8 m from panda-0's base, beyond a top-down reach: the food goes in pitched 25 degrees.
    toward = float(np.sign(pot.p[1] - float(ctl.arms[0].base.p[1])))
    closing = ctl.closing_axis(0, food.r[:, 1])
    over = Pose(
        [pot.p[0], pot.p[1] - 0.01 * toward, tasks.POT_TOP + 0.1],
        gripper_rotation(closing, math.radians(25) * _pitch_sign(closing, toward)),
    )
    yield from ctl.move({0: over.moved(dz=0.05), 1: lid_away}, 35)
    yield from ctl.move({0: over}, 10)
    yield from ctl.hold(2)
    yield from ctl.gripper({0: OPEN}, 8)
    yield from ctl.move({0: over.moved(dz=0.1)}, 15)
    yield from ctl.hold(10)


# ---------------------------------------------------------------------------------------------------------------
# TwoRobotStackCube-v1


def _cube_rotation(ctl: TwoArmController, i: int, cube: Pose, toward_y: float = 0.0, pitch: float = 0.0) -> np.ndarray:
    """A grasp of a cube closing along whichever of its horizontal face normals needs the least wrist turn, pitched
    by ``pitch`` about that axis (the pads stay on the same faces) towards world ``+y * toward_y``."""
    current = ctl.arms[i].pose.r[:, 1]
    axes = [cube.r[:, 0], cube.r[:, 1], -cube.r[:, 0], -cube.r[:, 1]]
    best = max(axes, key=lambda a: float(np.dot(a, current)))
    return gripper_rotation(best, pitch * _pitch_sign(best, toward_y) if pitch else 0.0)


def plan_two_robot_stack_cube(env: Any) -> Iterator[Action]:
    ctl = TwoArmController(env)
    u = ctl.env
    cube_a, cube_b, goal = actor_pose(u.cubeA), actor_pose(u.cubeB), actor_pose(u.goal_region)
    half = float(u.cube_half_size[2])
    grasp_a = Pose(cube_a.p, _cube_rotation(ctl, 0, cube_a))
    # The goal (y = -0.1) is 0.85 m from panda-1's base: out of a top-down reach, so panda-1 grasps and places B with
    # its gripper pitched 30 degrees towards the goal.
    toward = float(np.sign(goal.p[1] - float(ctl.arms[1].base.p[1])))
    grasp_b = Pose(cube_b.p, _cube_rotation(ctl, 1, cube_b, toward, math.radians(30)))
    yield from ctl.move({0: grasp_a.moved(dz=0.06), 1: grasp_b.moved(dz=0.06)}, 14)
    yield from ctl.move({0: grasp_a, 1: grasp_b}, 8)
    yield from ctl.gripper({0: CLOSED, 1: CLOSED}, 5)
    side_a = np.sign(float(ctl.arms[0].base.p[1]))
    park_a = Pose([grasp_a.p[0], 0.32 * side_a, 0.15], grasp_a.r)
    # B goes 0.025 m short of the goal's centre (success needs < 0.06), sparing panda-1 its stretched-elbow limit.
    place_b = Pose([goal.p[0], goal.p[1] - 0.025 * toward, half + 0.002], grasp_b.r)
    yield from ctl.move({0: park_a, 1: place_b.moved(dz=0.05)}, 16)
    place_b = _carried_to(ctl, 1, u.cubeB, place_b)
    yield from ctl.move({1: place_b}, 6)
    yield from ctl.gripper({1: OPEN}, 4)
    retreat_b = place_b.moved(dz=0.06)
    yield from ctl.move({1: retreat_b}, 5)
    cube_b = actor_pose(u.cubeB)
    stack_a = _carried_to(ctl, 0, u.cubeA, Pose(cube_b.p + np.array([0.0, 0.0, 2 * half + 0.004]), grasp_a.r))
    yield from ctl.move({0: stack_a.moved(dz=0.04), 1: retreat_b.moved(dy=0.2 * -side_a, dz=0.1)}, 14)
    stack_a = _carried_to(ctl, 0, u.cubeA, Pose(cube_b.p + np.array([0.0, 0.0, 2 * half + 0.004]), grasp_a.r))
    yield from ctl.move({0: stack_a}, 7)
    yield from ctl.gripper({0: OPEN}, 4)
    yield from ctl.move({0: stack_a.moved(dz=0.05)}, 6)
    yield from ctl.hold(2)


def _carried_to(ctl: TwoArmController, i: int, actor: Any, target: Pose) -> Pose:
    """The TCP goal that brings the object held by arm i to ``target``'s xy (keeping its z): the target shifted by
    the object's current xy offset from the arm's commanded TCP (its slip in the fingers and the arm's lag)."""
    offset = ctl.tcp(i).p - actor_pose(actor).p
    return Pose([target.p[0] + offset[0], target.p[1] + offset[1], target.p[2]], target.r)


PLANNERS: dict[str, Callable[[Any], Iterator[Action]]] = {
    "MangoLiftBarrier-v1": plan_lift_barrier,
    "MangoPlaceFood-v1": plan_place_food,
    "TwoRobotStackCube-v1": plan_two_robot_stack_cube,
}
