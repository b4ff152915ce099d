"""One Meta-World v3 task as a seeded, image-observing, snapshot-able environment.

The policy sees only what a VLA sees: camera images, proprioception (hand position and gripper opening)
and a language instruction. The full Meta-World observation (object and goal positions) is kept under
``obs["privileged"]`` for the scripted expert and for failure labelling, never for the learned policy.

Seeding: Meta-World's task-select wrapper recycles 50 pre-drawn layouts, so the raw
environment class is built directly, its random vector unfrozen and seeded, giving a fresh object/goal
layout for every seed.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

from vlashield.envs.actions import METAWORLD_ACTIONS
from vlashield.envs.rendering import CameraRenderer, apply_fast_render_settings
from vlashield.envs.tasks import TaskSpec, get_task

__all__ = ["CAMERAS", "EnvConfig", "EnvSnapshot", "MetaWorldTaskEnv", "PhysicsSignals"]

CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
ARM_JOINTS = tuple(f"right_j{i}" for i in range(7))
_ROBOT_ROOT = "right_arm_base_link"
_PADS = ("leftpad_geom", "rightpad_geom")


@dataclass
class EnvConfig:
    """How one task is observed and how long an episode lasts."""

    # Task
    task: str = "push"
    max_steps: int | None = None  # None: the task's own horizon (TaskSpec.max_steps)
    paraphrase: bool = True  # pick the instruction paraphrase from the seed (else always the canonical one)
    # Cameras and rendering
    cameras: tuple[str, ...] = ("corner",)
    image_size: int = 96  # square images, pixels
    camera_fovy: dict[str, float] = field(default_factory=lambda: {"corner": 32.0})  # narrowed to fill frame
    fast_render: bool = True  # no shadows, reflections or multisampling (~10x faster on the CPU)
    render: bool = True  # False: no images at all (labelling replays, state-only experts)

    def validate(self) -> TaskSpec:
        spec = get_task(self.task)
        if self.max_steps is not None and self.max_steps <= 0:
            raise ValueError(f"max_steps must be positive, got {self.max_steps}")
        if self.image_size < 16:
            raise ValueError(f"image_size must be at least 16 pixels, got {self.image_size}")
        unknown = [c for c in (*self.cameras, *self.camera_fovy) if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}; valid cameras: {', '.join(CAMERAS)}")
        if self.render and not self.cameras:
            raise ValueError("render=True needs at least one camera")
        return spec


@dataclass
class PhysicsSignals:
    """Privileged per-step physics read-outs used to detect failure events (units: metres, newtons)."""

    tcp: np.ndarray  # (3,) tool-centre point
    object_pos: np.ndarray  # (3,) position of the first manipulated body
    gripper: float  # gripper opening in [-1, 1] as in obs[3]
    object_contact: bool  # any robot geom touches a manipulated body
    object_grasped: bool  # both finger pads touch a manipulated body
    fixture_force: float  # largest normal force between robot and table/walls/fixtures, N
    success: bool
    reward: float  # Meta-World's shaped reward, 0-10


@dataclass
class EnvSnapshot:
    """Everything needed to continue an episode exactly from one step: MuJoCo state + Python-side state."""

    physics: np.ndarray
    python_state: dict[str, Any]
    seed: int
    step: int
    privileged: np.ndarray
    instruction: str


def camera_fovy(env: Any, camera: str) -> float:
    """The vertical field of view of ``env``'s ``camera`` (degrees), from its MuJoCo model (a method of
    every task environment: the view rectifier turns cameras back with it)."""
    return float(env.model.cam_fovy[env.model.camera(camera).id])


def camera_mounted(env: Any, camera: str) -> bool:
    """Whether ``env``'s ``camera`` rides a body (a wrist camera) rather than the world: a knock turns it
    about its own mount, which a rotation of its image undoes (a method of every task environment; the
    camera-shift perturbation orbits the others, the view rectifier turns these back by default)."""
    return bool(env.model.cam_bodyid[env.model.camera(camera).id] != 0)


def pose_cameras(env: Any, before_render: Callable[[], None] | None) -> None:
    """Put ``env``'s cameras at their nominal poses (``env.nominal_cam_*``), let ``before_render`` move
    them, and derive the camera frames rendering reads (data.cam_x*, from model.cam_*)."""
    env.model.cam_pos[:] = env.nominal_cam_pos
    env.model.cam_quat[:] = env.nominal_cam_quat
    env.model.cam_mat0[:] = env.nominal_cam_mat0
    if before_render is not None:
        before_render()
    mujoco.mj_camlight(env.model, env.data)


class LazyImages(Mapping):
    """``{camera: (H, W, 3) uint8}`` rendered on first access, for the state the observation was made in."""

    def __init__(self, env: Any, version: int, before_render, after_render):  # Meta-World's or LIBERO's
        self._env, self._version = env, version
        self._hooks = (before_render, after_render)
        self._images: dict[str, np.ndarray] | None = None

    def _load(self) -> dict[str, np.ndarray]:
        if self._images is None:
            if self._env._version != self._version:
                raise RuntimeError("these images were never rendered and the environment has moved on since")
            self._images = self._env._render(*self._hooks)
        return self._images

    @property
    def rendered(self) -> bool:
        """Whether someone read the images (they are rendered only then)."""
        return self._images is not None

    def __getitem__(self, camera: str) -> np.ndarray:
        return self._load()[camera]

    def __contains__(self, camera: object) -> bool:
        return camera in self._env.config.cameras

    def __iter__(self) -> Iterator[str]:
        return iter(self._env.config.cameras)

    def __len__(self) -> int:
        return len(self._env.config.cameras)


class MetaWorldTaskEnv:
    """A seeded Meta-World task returning VLA-style observations.

    ``obs`` is a dict: ``images`` {camera: (H, W, 3) uint8}, ``state`` (4,) float32 [hand xyz (m), gripper],
    ``instruction`` str, ``task`` str, ``privileged`` (39,) float64 Meta-World observation.
    """

    action_space = METAWORLD_ACTIONS  # what ``step`` takes (vlashield.envs.actions)

    def __init__(self, config: EnvConfig | None = None):
        self.config = config or EnvConfig()
        self.spec: TaskSpec = self.config.validate()
        self.max_steps = self.config.max_steps or self.spec.max_steps
        env = ALL_V3_ENVIRONMENTS[self.spec.env_name]()
        env._partially_observable = False  # the expert needs the goal in the observation vector
        env.__dict__.pop("sawyer_observation_space", None)  # cached with the goal clipped to zero
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.max_path_length = self.max_steps + 1  # we enforce the horizon; Meta-World must not raise first
        self._mw = env
        self.model: mujoco.MjModel = env.model
        self.data: mujoco.MjData = env.data
        self.nominal_cam_pos = self.model.cam_pos.copy()
        self.nominal_cam_quat = self.model.cam_quat.copy()
        self.nominal_cam_mat0 = self.model.cam_mat0.copy()  # world orientation of body-tracking cameras
        for name, fovy in self.config.camera_fovy.items():
            self.model.cam_fovy[self.model.camera(name).id] = fovy
        if self.spec.goal_marker_radius is not None:
            self.model.site_size[self.model.site("goal").id, 0] = self.spec.goal_marker_radius
        if self.config.fast_render:
            apply_fast_render_settings(self.model)
        self._renderer = (
            CameraRenderer(self.model, self.config.image_size, self.config.image_size)
            if self.config.render
            else None
        )
        self._index_geoms()
        self.arm_qpos_idx = np.array([self.model.joint(j).qposadr[0] for j in ARM_JOINTS])
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.t = 0
        self.seed: int | None = None
        self.instruction = self.spec.instructions[0]
        self._privileged = np.zeros(39)
        self._last_info: dict[str, Any] = {}
        self._version = 0  # bumped whenever the simulator state changes (stale lazy images then refuse)

    # ----------------------------------------------------------------------------------------- episode
    def reset(self, seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
        """Start the episode fixed by ``seed``: its object/goal layout and instruction paraphrase."""
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        self._version += 1
        self._mw.seed(self.seed)
        privileged, _ = self._mw.reset()
        mujoco.mj_forward(self.model, self.data)  # the reset draws twice; refresh sites before rendering
        self._privileged = np.asarray(privileged, dtype=np.float64)
        self.t = 0
        n = len(self.spec.instructions)
        self.instruction = self.spec.instructions[self.seed % n if self.config.paraphrase else 0]
        self._last_info = {"success": False}
        return self.observe(), {"seed": self.seed, "layout": self.layout()}

    def advance(self, action: np.ndarray) -> tuple[float, dict[str, Any]]:
        """Run the physics for one control step with ``action`` (4,) in [-1, 1]; no rendering."""
        if self.seed is None:
            raise RuntimeError("call reset(seed) before stepping")
        if self.t >= self.max_steps:
            raise RuntimeError(f"episode is over (max_steps={self.max_steps}); call reset(seed)")
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,):
            raise ValueError(f"action must have shape (4,), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action has non-finite values: {action}")
        self._version += 1
        privileged, reward, _, _, info = self._mw.step(np.clip(action, -1.0, 1.0).astype(np.float32))
        self._privileged = np.asarray(privileged, dtype=np.float64)
        self.t += 1
        self._last_info = {k: float(v) for k, v in info.items()}
        self._last_info["success"] = bool(info["success"])
        self._last_info["reward"] = float(reward)
        return float(reward), self._last_info

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Gymnasium-style step: ``(obs, reward, terminated, truncated, info)``; terminated on success."""
        reward, info = self.advance(action)
        return self.observe(), reward, info["success"], self.t >= self.max_steps, info

    def observe(
        self,
        before_render: Callable[[], None] | None = None,
        after_render: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None,
    ) -> dict[str, Any]:
        """The observation for the current state.

        Images render lazily, on first access, so a policy that only looks when it computes a new action
        chunk pays for rendering only then. ``before_render`` may move cameras (poses are nominal
        otherwise) and ``after_render`` may edit the images: this is where perturbations act.
        """
        images: Mapping[str, np.ndarray] = {}
        if self._renderer is not None:
            images = LazyImages(self, self._version, before_render, after_render)
        return {
            "images": images,
            "state": self._privileged[:4].astype(np.float32),
            "instruction": self.instruction,
            "task": self.spec.name,
            "privileged": self._privileged.copy(),
        }

    def _render(self, before_render, after_render) -> dict[str, np.ndarray]:
        pose_cameras(self, before_render)
        renderer = self._renderer
        assert renderer is not None  # observe() renders only an env made with render=True
        images = {cam: renderer.render(self.data, cam) for cam in self.config.cameras}
        return images if after_render is None else after_render(images)

    def refresh_privileged(self) -> None:
        """Recompute the current-frame part of the privileged observation after the state was edited."""
        self._version += 1
        mujoco.mj_forward(self.model, self.data)
        self._privileged[:18] = self._mw._get_curr_obs_combined_no_goal()

    def layout(self) -> np.ndarray:
        """The episode's random layout vector (object and goal positions) drawn from the seed."""
        return np.array(self._mw._last_rand_vec, dtype=np.float64)

    camera_fovy = camera_fovy
    camera_mounted = camera_mounted

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------------------------ privileged
    def _index_geoms(self) -> None:
        m = self.model
        root = m.body(_ROBOT_ROOT).id
        robot_body = np.zeros(m.nbody, dtype=bool)
        for b in range(1, m.nbody):
            parent = b
            while parent not in (0, root):
                parent = m.body_parentid[parent]
            robot_body[b] = parent == root
        object_ids = {m.body(name).id for name in self.spec.object_bodies}
        object_body = np.array([b in object_ids for b in range(m.nbody)])
        mocap_body = m.body_mocapid >= 0
        geom_body = m.geom_bodyid
        self._robot_geom = robot_body[geom_body]
        self._object_geom = object_body[geom_body]
        self._fixture_geom = ~(robot_body | object_body | mocap_body)[geom_body]
        self._pad_geoms = {m.geom(name).id for name in _PADS}
        self._object_body = m.body(self.spec.object_bodies[0]).id
        self._force = np.zeros(6)

    def physics_signals(self) -> PhysicsSignals:
        """Contacts, forces and positions for the current state (privileged; for labels only)."""
        m, d = self.model, self.data
        contact, fixture_force, pads = False, 0.0, set()
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = c.geom1, c.geom2
            if self._robot_geom[g1] == self._robot_geom[g2]:
                continue
            robot, other = (g1, g2) if self._robot_geom[g1] else (g2, g1)
            if self._object_geom[other]:
                contact = True
                if robot in self._pad_geoms:
                    pads.add(robot)
            elif self._fixture_geom[other]:
                mujoco.mj_contactForce(m, d, i, self._force)
                fixture_force = max(fixture_force, abs(float(self._force[0])))
        return PhysicsSignals(
            tcp=np.array(self._mw.tcp_center, dtype=np.float64),
            object_pos=d.xpos[self._object_body].copy(),
            gripper=float(self._privileged[3]),
            object_contact=contact,
            object_grasped=len(pads) == 2,
            fixture_force=fixture_force,
            success=bool(self._last_info.get("success", False)),
            reward=float(self._last_info.get("reward", 0.0)),
        )

    # ------------------------------------------------------------------------------------- snapshots
    def snapshot(self) -> EnvSnapshot:
        """Save the full state: MuJoCo integration state plus Meta-World's Python-side episode state."""
        physics = np.empty(mujoco.mj_stateSize(self.model, self._state_spec))
        mujoco.mj_getState(self.model, self.data, physics, self._state_spec)
        python_state = {
            k: copy.deepcopy(v)
            for k, v in vars(self._mw).items()
            if isinstance(v, (np.ndarray, int, float, bool, np.generic)) or v is None
        }
        if self.seed is None:
            raise RuntimeError("nothing to snapshot before reset(seed)")
        return EnvSnapshot(
            physics, python_state, self.seed, self.t, self._privileged.copy(), self.instruction
        )

    def restore(self, snapshot: EnvSnapshot) -> None:
        """Return to ``snapshot`` exactly: replaying the same actions gives the same observations."""
        self._version += 1
        mujoco.mj_setState(self.model, self.data, snapshot.physics, self._state_spec)
        for k, v in snapshot.python_state.items():
            setattr(self._mw, k, copy.deepcopy(v))
        mujoco.mj_forward(self.model, self.data)
        # mj_forward's constraint solver rewrites qacc_warmstart (by ~1e-14 here): put it back, or a branch
        # drifts from the original run ~100 steps later (measured), as chaotic contact dynamics amplify it
        mujoco.mj_setState(self.model, self.data, snapshot.physics, self._state_spec)
        self.seed, self.t, self.instruction = snapshot.seed, snapshot.step, snapshot.instruction
        self._privileged = snapshot.privileged.copy()
        self._last_info = {"success": False}
