"""Mango's two-arm ManiSkill 3 tasks, modelled on RoboFactory's ``LiftBarrier-rf`` and ``PlaceFood-rf``.

:func:`register` imports ManiSkill and registers ``MangoLiftBarrier-v1`` and ``MangoPlaceFood-v1`` once (importing
this module imports no ManiSkill). Both need nothing downloaded: the table is ManiSkill's bundled
``TableSceneBuilder`` table (its top at z = 0, as RoboFactory's scaled table) and every object is built from boxes and
cylinders with ManiSkill's actor builder.

What is RoboFactory's (``robofactory/configs/table/{lift_barrier,place_food}.yaml`` and ``tasks/*.py``):

- Two Pandas, ``robot_uids=("panda", "panda")``, agents ``panda-0`` and ``panda-1``; bases at p=[0, -0.75, 0] yaw +π/2
  and p=[0, 0.75, 0] yaw -π/2; reset qpos exactly the yaml's, no noise (its ``randq_scale`` is 0): LiftBarrier
  [0, π/8, 0, -5π/8, 0, 3π/4, π/4, 0.04, 0.04], PlaceFood the same with joint 4 at -3π/4.
- ``control_mode="pd_joint_pos"`` (the default; every mode of the Panda is available), 8-D action per agent (7
  absolute joint targets + gripper in [-1, 1], open = 1), ``max_episode_steps=500``, dense reward 0,
  ``_get_obs_extra`` = {}, ``evaluate()`` returns only ``success``.
- Cameras ``head_camera_agent0`` (look_at [-0.5, 0.115, 0.4] → [0, -0.235, 0.1]), ``head_camera_agent1``
  (look_at [0.5, -0.115, 0.4] → [0, 0.235, 0.1]) and ``head_camera_global`` (p=[0.538897, 0.0328311, 0.7419],
  q=[0.00132558, -0.278757, 0.00042972, 0.960361]), all fixed world cameras, 320×240, fov π/2, far 10, near 0.01
  (LiftBarrier) or 0.1 (PlaceFood). ``sensor_configs=dict(width=64, height=64)`` overrides all three.
- Randomization. RoboFactory's scene builder draws ``p = ppos + randp_scale * np.random.rand(3)``: uniform in
  [0, scale), one-sided, not ±scale. Here the same ranges are drawn with ManiSkill's seeded episode RNG (torch under
  ``env.reset(seed=...)``), so the same seed gives the same scene (RoboFactory uses the unseeded global NumPy RNG):
  LiftBarrier: barrier x ∈ [-0.15, 0.15), y ∈ [-0.025, 0.025), z = 0.007. PlaceFood: pot x ∈ [-0.15, 0.15),
  y = 0.05; the food is then moved to (pot x, pot y - 0.25) as RoboFactory's ``_initialize_episode`` does (so its
  own x draw is overwritten).
- Success, exactly RoboFactory's: LiftBarrier ``barrier.z > panda-0 base z + 0.15``; PlaceFood
  ``food.z < panda-0 base z + 0.1`` and the xy distance food–pot < 0.1 (pot = its actor origin).

What differs, and why:

- Simulation frequency. RoboFactory's ``SimConfig(sim_freq=20)`` leaves ``control_freq`` at ManiSkill's default 20, so
  it really means one 50 ms PhysX step per control step (ManiSkill's default is sim 100 Hz / control 20 Hz, five
  substeps). Here: ``sim_freq=100, control_freq=20``. The control rate (the rate of actions and observations, which is
  what the data and the policies see) is RoboFactory's; the five substeps keep grasps and stacked contacts stable,
  which a 50 ms step does not for light objects held between two fingers.
- Geometry (RoboFactory's meshes are downloaded assets). The barrier is a beam 0.6 × 0.04 × 0.05 m (RoboFactory's
  mesh scale is 0.6 × 0.6 × 0.2) with two upright handles 0.03 × 0.03 × 0.07 m on top at ±0.25 m from its centre, one
  per arm; its bottom is 7 mm below its origin, so it rests on the table at RoboFactory's z = 0.007; mass 0.1 kg as
  RoboFactory's (inertia from the boxes: RoboFactory's [0, 0.1, 0] is degenerate), friction 0.3 as its material.
- Orientation: RoboFactory's barrier and food quaternions ([0.732, 0.007, -0.009, 0.681] and [0.733, 0.082, -0.011,
  0.675]) are mostly a yaw (85.8° and 84.8°) plus a small tilt of the mesh frames; here the objects take the yaw
  only, so they rest flat. The barrier's and food's long axes are their local x, so both lie nearly along world y,
  between the arms.
- PlaceFood's pot. RoboFactory's pot is an articulated URDF (scale 0.2) with its root link fixed, and its planner has
  panda-1 grasp the pot at an annotated point and raise it 0.3 m while panda-0 carries the meat into the pot; Mango
  models that as a fixed pot with a loose lid. The pot is kinematic (fixed, as RoboFactory's root link) with its
  origin at RoboFactory's p (z = 0.08): a round plate 0.01 m thick on the table and a ring of 16 wall boxes, inner
  radius 0.094 m, top at z = 0.09. The lid is a dynamic disc (radius 0.11 m, 0.1 kg) resting on the rim with a
  0.03 × 0.03 × 0.04 m knob that panda-1 grasps; the food cannot enter while it is on. The food is a box 0.08 × 0.04 ×
  0.04 m (long axis local x), 0.5 kg and friction 0.5 / 0.3 as RoboFactory's meat, resting on the table. The
  success predicate is unchanged (it does not look at the lid).
- The human-render camera keeps RoboFactory's pose but renders 512×288 (RoboFactory: 3840×2160, videos only).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

LIFT_BARRIER_ID = "MangoLiftBarrier-v1"
PLACE_FOOD_ID = "MangoPlaceFood-v1"
ENV_IDS = (LIFT_BARRIER_ID, PLACE_FOOD_ID)
MAX_EPISODE_STEPS = 500  # RoboFactory's, for both tasks
SIM_FREQ = 100
CONTROL_FREQ = 20
ROBOT_UIDS = ("panda", "panda")
AGENT_UIDS = ("panda-0", "panda-1")
BASE_POSITIONS = ((0.0, -0.75, 0.0), (0.0, 0.75, 0.0))
BASE_YAWS = (math.pi / 2, -math.pi / 2)
LIFT_BARRIER_QPOS = (0.0, math.pi / 8, 0.0, -5 * math.pi / 8, 0.0, 3 * math.pi / 4, math.pi / 4, 0.04, 0.04)
PLACE_FOOD_QPOS = (0.0, math.pi / 8, 0.0, -3 * math.pi / 4, 0.0, 3 * math.pi / 4, math.pi / 4, 0.04, 0.04)
CAMERA_NAMES = ("head_camera_agent0", "head_camera_agent1", "head_camera_global")
CAMERA_WIDTH, CAMERA_HEIGHT, CAMERA_FOV, CAMERA_FAR = 320, 240, math.pi / 2, 10.0
LIFT_SUCCESS_HEIGHT = 0.15  # barrier z above panda-0's base z
FOOD_SUCCESS_HEIGHT = 0.1  # food z below panda-0's base z + this
FOOD_SUCCESS_RADIUS = 0.1  # xy distance food-pot


def _yaw(q: tuple[float, float, float, float]) -> float:
    """The yaw (about world z) of a wxyz quaternion, its tilt dropped."""
    w, _, _, z = q
    return 2.0 * math.atan2(z, w)


# Barrier: RoboFactory's ppos / randp_scale / (yaw of) qpos, and Mango's box geometry.
BARRIER_P = (-0.15, -0.025, 0.007)
BARRIER_RANDP = (0.3, 0.05, 0.0)
BARRIER_YAW = _yaw((0.7320, 0.0070, -0.0090, 0.6810))
BARRIER_BEAM_HALF = (0.30, 0.02, 0.025)
BARRIER_HANDLE_HALF = (0.015, 0.015, 0.035)
BARRIER_HANDLE_X = 0.25  # handles at local x = ±this; the one at -x (rotated towards -y) is panda-0's
BARRIER_BOTTOM = -0.007  # local z of the barrier's bottom face
BARRIER_MASS = 0.1
BARRIER_FRICTION = 0.3

# Place food: RoboFactory's pot / meat ppos and randp_scale, Mango's geometry.
POT_P = (-0.15, 0.05, 0.08)
POT_RANDP = (0.3, 0.0, 0.0)
FOOD_Y_OFFSET = -0.25  # food (x, y) = (pot x, pot y - 0.25), as RoboFactory's _initialize_episode
FOOD_YAW = _yaw((0.733, 0.082, -0.011, 0.675))
FOOD_HALF = (0.04, 0.02, 0.02)
FOOD_MASS = 0.5
FOOD_FRICTION = (0.5, 0.3)
POT_PLATE_RADIUS = 0.115
POT_PLATE_HALF_THICKNESS = 0.005
POT_WALL_RADIUS = 0.1  # wall boxes' centre radius
POT_WALL_HALF_THICKNESS = 0.006
POT_WALLS = 16
POT_TOP = 0.09  # world z of the rim (the pot origin is at RoboFactory's z = 0.08)
LID_RADIUS = 0.11
LID_HALF_THICKNESS = 0.006
LID_KNOB_HALF = (0.015, 0.015, 0.02)
LID_MASS = 0.1

_CLASSES: dict[str, Any] = {}


def _camera_configs(near: float) -> list[Any]:
    import sapien
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils

    poses = (
        sapien_utils.look_at([-0.5, 0.115, 0.4], [0.0, -0.235, 0.1]),
        sapien_utils.look_at([0.5, -0.115, 0.4], [0.0, 0.235, 0.1]),
        sapien.Pose([0.538897, 0.0328311, 0.7419], [0.00132558, -0.278757, 0.00042972, 0.960361]),
    )
    return [
        CameraConfig(uid, pose, CAMERA_WIDTH, CAMERA_HEIGHT, CAMERA_FOV, near, CAMERA_FAR)
        for uid, pose in zip(CAMERA_NAMES, poses, strict=True)
    ]


def _define() -> dict[str, Any]:
    """Define the env classes (importing ManiSkill); cached."""
    if _CLASSES:
        return _CLASSES
    import sapien
    import torch
    from mani_skill.envs.sapien_env import BaseEnv
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils.scene_builder.table import TableSceneBuilder
    from mani_skill.utils.structs.pose import Pose
    from mani_skill.utils.structs.types import GPUMemoryConfig, SimConfig
    from transforms3d.euler import euler2quat

    def yaw_q(yaw: float) -> list[float]:
        return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]

    class MangoTwoPandaEnv(BaseEnv):
        """Two facing Pandas on ManiSkill's table, RoboFactory's frame and cameras (see the module docstring)."""

        SUPPORTED_ROBOTS: ClassVar[list[tuple[str, str]]] = [ROBOT_UIDS]
        INIT_QPOS: tuple[float, ...] = LIFT_BARRIER_QPOS
        CAMERA_NEAR = 0.01

        def __init__(
            self, *args: Any, robot_uids: Any = ROBOT_UIDS, control_mode: str | None = "pd_joint_pos", **kwargs: Any
        ) -> None:
            super().__init__(*args, robot_uids=robot_uids, control_mode=control_mode, **kwargs)

        @property
        def _default_sim_config(self) -> SimConfig:
            return SimConfig(
                sim_freq=SIM_FREQ,
                control_freq=CONTROL_FREQ,
                gpu_memory_config=GPUMemoryConfig(found_lost_pairs_capacity=2**25, max_rigid_patch_count=2**18),
            )

        @property
        def _default_sensor_configs(self) -> list[Any]:
            return _camera_configs(self.CAMERA_NEAR)

        @property
        def _default_human_render_camera_configs(self) -> Any:
            pose = sapien.Pose([0.47604, -0.25061, 0.6932], [0.175198, -0.26936, 0.0499518, 0.945651])
            return CameraConfig("render_camera", pose, 512, 288, 1.0, 0.01, 10.0)

        def _load_agent(self, options: dict) -> None:
            super()._load_agent(options, [sapien.Pose(p=list(p)) for p in BASE_POSITIONS])

        def _load_scene(self, options: dict) -> None:
            self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=0.0)
            self.table_scene.build()
            self._build_objects()

        def _build_objects(self) -> None:
            raise NotImplementedError

        def _place_objects(self, b: int) -> None:
            raise NotImplementedError

        def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
            with torch.device(self.device):
                b = len(env_idx)
                qpos = torch.tensor(self.INIT_QPOS, dtype=torch.float32).repeat(b, 1)
                for agent, p, yaw in zip(self.agent.agents, BASE_POSITIONS, BASE_YAWS, strict=True):
                    agent.reset(qpos)
                    agent.robot.set_pose(sapien.Pose(list(p), q=euler2quat(0, 0, yaw)))
                self._place_objects(b)

        def _uniform(self, b: int, low: tuple[float, ...], scale: tuple[float, ...]) -> torch.Tensor:
            """RoboFactory's ``low + scale * U[0, 1)`` per coordinate, from the seeded torch RNG."""
            return torch.tensor(low, dtype=torch.float32) + torch.tensor(scale, dtype=torch.float32) * torch.rand(
                (b, len(low))
            )

        def _get_obs_extra(self, info: dict) -> dict:
            return {}

        def compute_dense_reward(self, obs: Any, action: Any, info: dict) -> torch.Tensor:
            return torch.zeros(self.num_envs, device=self.device)

        def compute_normalized_dense_reward(self, obs: Any, action: Any, info: dict) -> torch.Tensor:
            return torch.zeros(self.num_envs, device=self.device)

    class MangoLiftBarrierEnv(MangoTwoPandaEnv):
        """Lift a barrier by its two handles, one per arm, above 0.15 m (RoboFactory's LiftBarrier)."""

        INIT_QPOS = LIFT_BARRIER_QPOS
        CAMERA_NEAR = 0.01

        def _build_objects(self) -> None:
            builder = self.scene.create_actor_builder()
            material = sapien.pysapien.physx.PhysxMaterial(
                static_friction=BARRIER_FRICTION, dynamic_friction=BARRIER_FRICTION, restitution=0.0
            )
            bx, by, bz = BARRIER_BEAM_HALF
            hx, hy, hz = BARRIER_HANDLE_HALF
            beam_z = BARRIER_BOTTOM + bz
            handle_z = BARRIER_BOTTOM + 2 * bz + hz
            volume = 8 * (bx * by * bz + 2 * hx * hy * hz)
            density = BARRIER_MASS / volume
            beam_pose = sapien.Pose([0.0, 0.0, beam_z])
            builder.add_box_collision(beam_pose, [bx, by, bz], material=material, density=density)
            builder.add_box_visual(
                beam_pose, [bx, by, bz], material=sapien.render.RenderMaterial(base_color=[0.85, 0.55, 0.1, 1])
            )
            for sign in (-1.0, 1.0):
                pose = sapien.Pose([sign * BARRIER_HANDLE_X, 0.0, handle_z])
                builder.add_box_collision(pose, [hx, hy, hz], material=material, density=density)
                builder.add_box_visual(
                    pose, [hx, hy, hz], material=sapien.render.RenderMaterial(base_color=[0.2, 0.2, 0.2, 1])
                )
            builder.initial_pose = sapien.Pose(p=[0.0, 0.0, 1.0])
            self.barrier = builder.build(name="barrier")

        def _place_objects(self, b: int) -> None:
            p = self._uniform(b, BARRIER_P, BARRIER_RANDP)
            q = torch.tensor(yaw_q(BARRIER_YAW), dtype=torch.float32).repeat(b, 1)
            self.barrier.set_pose(Pose.create_from_pq(p, q))

        def evaluate(self) -> dict:
            base_z = self.agent.agents[0].robot.pose.p[..., 2]
            return {"success": self.barrier.pose.p[..., 2] > base_z + LIFT_SUCCESS_HEIGHT}

    class MangoPlaceFoodEnv(MangoTwoPandaEnv):
        """Lift the pot's lid (panda-1) and put the food in the pot (panda-0) (RoboFactory's PlaceFood)."""

        INIT_QPOS = PLACE_FOOD_QPOS
        CAMERA_NEAR = 0.1

        def _build_objects(self) -> None:
            grey = sapien.render.RenderMaterial(base_color=[0.45, 0.45, 0.5, 1])
            down = POT_TOP - POT_P[2]  # local z of the rim
            bottom = -POT_P[2]  # local z of the table
            builder = self.scene.create_actor_builder()
            axis_z = sapien.Pose(q=euler2quat(0, -math.pi / 2, 0))  # SAPIEN cylinders lie along x
            plate = sapien.Pose([0.0, 0.0, bottom + POT_PLATE_HALF_THICKNESS], axis_z.q)
            builder.add_cylinder_collision(plate, POT_PLATE_RADIUS, POT_PLATE_HALF_THICKNESS)
            builder.add_cylinder_visual(plate, POT_PLATE_RADIUS, POT_PLATE_HALF_THICKNESS, material=grey)
            wall_bottom = bottom + 2 * POT_PLATE_HALF_THICKNESS
            wall_half_z = (down - wall_bottom) / 2
            half_w = POT_WALL_RADIUS * math.tan(math.pi / POT_WALLS) + POT_WALL_HALF_THICKNESS
            for k in range(POT_WALLS):
                a = 2 * math.pi * k / POT_WALLS
                pose = sapien.Pose(
                    [POT_WALL_RADIUS * math.cos(a), POT_WALL_RADIUS * math.sin(a), wall_bottom + wall_half_z],
                    euler2quat(0, 0, a),
                )
                half = [POT_WALL_HALF_THICKNESS, half_w, wall_half_z]
                builder.add_box_collision(pose, half)
                builder.add_box_visual(pose, half, material=grey)
            builder.initial_pose = sapien.Pose(p=list(POT_P))
            self.pot = builder.build_kinematic(name="pot")

            builder = self.scene.create_actor_builder()
            dark = sapien.render.RenderMaterial(base_color=[0.15, 0.15, 0.15, 1])
            disc = sapien.Pose([0.0, 0.0, LID_HALF_THICKNESS], axis_z.q)
            kx, ky, kz = LID_KNOB_HALF
            knob = sapien.Pose([0.0, 0.0, 2 * LID_HALF_THICKNESS + kz])
            volume = math.pi * LID_RADIUS**2 * 2 * LID_HALF_THICKNESS + 8 * kx * ky * kz
            builder.add_cylinder_collision(disc, LID_RADIUS, LID_HALF_THICKNESS, density=LID_MASS / volume)
            builder.add_cylinder_visual(disc, LID_RADIUS, LID_HALF_THICKNESS, material=grey)
            builder.add_box_collision(knob, LID_KNOB_HALF, density=LID_MASS / volume)
            builder.add_box_visual(knob, LID_KNOB_HALF, material=dark)
            builder.initial_pose = sapien.Pose(p=[0.0, 0.0, 1.5])
            self.lid = builder.build(name="lid")

            builder = self.scene.create_actor_builder()
            material = sapien.pysapien.physx.PhysxMaterial(
                static_friction=FOOD_FRICTION[0], dynamic_friction=FOOD_FRICTION[1], restitution=0.0
            )
            volume = 8 * FOOD_HALF[0] * FOOD_HALF[1] * FOOD_HALF[2]
            builder.add_box_collision(sapien.Pose(), FOOD_HALF, material=material, density=FOOD_MASS / volume)
            builder.add_box_visual(
                sapien.Pose(), FOOD_HALF, material=sapien.render.RenderMaterial(base_color=[0.8, 0.25, 0.2, 1])
            )
            builder.initial_pose = sapien.Pose(p=[0.0, 0.0, 2.0])
            self.food = builder.build(name="food")

        def _place_objects(self, b: int) -> None:
            pot_p = self._uniform(b, POT_P, POT_RANDP)
            self.pot.set_pose(Pose.create_from_pq(pot_p, torch.tensor([1.0, 0, 0, 0]).repeat(b, 1)))
            lid_p = pot_p.clone()
            lid_p[:, 2] = POT_TOP
            self.lid.set_pose(Pose.create_from_pq(lid_p, torch.tensor([1.0, 0, 0, 0]).repeat(b, 1)))
            food_p = pot_p.clone()
            food_p[:, 1] += FOOD_Y_OFFSET
            food_p[:, 2] = FOOD_HALF[2]
            q = torch.tensor(yaw_q(FOOD_YAW), dtype=torch.float32).repeat(b, 1)
            self.food.set_pose(Pose.create_from_pq(food_p, q))

        def evaluate(self) -> dict:
            base_z = self.agent.agents[0].robot.pose.p[..., 2]
            food, pot = self.food.pose.p, self.pot.pose.p
            distance = torch.linalg.norm(food[..., :2] - pot[..., :2], dim=-1)
            low = food[..., 2] < base_z + FOOD_SUCCESS_HEIGHT
            return {"success": low & (distance < FOOD_SUCCESS_RADIUS)}

    _CLASSES.update({LIFT_BARRIER_ID: MangoLiftBarrierEnv, PLACE_FOOD_ID: MangoPlaceFoodEnv})
    return _CLASSES


def register() -> None:
    """Register ``MangoLiftBarrier-v1`` and ``MangoPlaceFood-v1`` with ManiSkill (and Gymnasium), once."""
    from mani_skill.utils.registration import REGISTERED_ENVS, register_env

    for env_id, cls in _define().items():
        if env_id not in REGISTERED_ENVS:
            register_env(env_id, max_episode_steps=MAX_EPISODE_STEPS)(cls)
