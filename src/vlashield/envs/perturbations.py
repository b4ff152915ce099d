"""The paper's perturbation taxonomy (Table 1) as small composable objects.

A perturbation has a ``strength``, a :class:`Schedule` saying at which steps it is active, and a
``stage``: where its damage enters the policy's forward pass (``action_expert`` for motor commands and
joint dynamics, ``vision_upstream`` for pixels and viewpoint). It edits exactly one thing:

=================  ============================  ===========================================  ==========
family             edits                         strength (unit)                              stage
=================  ============================  ===========================================  ==========
``action_noise``   the executed action           std of Gaussian noise (action units, [-1,1])  action
``joint_noise``    arm joint angles (qpos)       std of Gaussian kick per joint (rad)          action
``image_blur``     every camera image            Gaussian blur sigma (pixels)                  vision
``camera_shift``   the camera pose               orbit angle about the workspace (degrees)     vision
=================  ============================  ===========================================  ==========

Determinism: every random draw is a pure function of (episode seed, perturbation name, step index), via
``numpy.random.default_rng([seed, crc32(name), step])``. The same seed therefore gives the same noise
whatever the policy does, so shielded and unshielded runs see the same perturbation realisation.
Action and joint draws at control step t use index t; image and camera draws for the observation that
follows step t use index t + 1 (the reset observation is index 0).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import mujoco
import numpy as np
from scipy.ndimage import gaussian_filter

from vlashield.envs.action_domain import ACTION_DOMAIN
from vlashield.envs.corruptions import CORRUPTIONS
from vlashield.envs.perturbation_base import (
    ACTION_EXPERT,
    CONTINUOUS,
    EPISODE_DRAW,
    VISION_UPSTREAM,
    Perturbation,
    Schedule,
)
from vlashield.io import json_ready

if TYPE_CHECKING:
    from vlashield.envs.metaworld_env import EnvSnapshot, MetaWorldTaskEnv

__all__ = [
    "ACTION_DOMAIN_VARIANTS",
    "ACTION_EXPERT",
    "CORRUPTION_VARIANTS",
    "EPISODE_DRAW",
    "FAMILIES",
    "KINDS",
    "STRENGTH_GRIDS",
    "TABLE1_VARIANTS",
    "VARIANTS",
    "VISION_UPSTREAM",
    "ActionNoise",
    "CameraShift",
    "Combined",
    "ImageBlur",
    "JointNoise",
    "Nominal",
    "Perturbation",
    "PerturbedEnv",
    "PerturbedSnapshot",
    "Schedule",
    "VariantSpec",
    "make_variant",
]

WINDOW_CUTOFFS = (50, 100, 150)  # the paper's cutoff steps for windowed variants


def _intermittent(cutoff: int) -> Schedule:
    """Bursts of 10 active steps every 20, ending at ``cutoff``: the paper's windowed variants."""
    return Schedule(start=0, stop=cutoff, period=20, on=10)


@dataclass
class Nominal(Perturbation):
    family: ClassVar[str] = "nominal"


@dataclass
class ActionNoise(Perturbation):
    """Gaussian noise of std ``strength`` added to the executed action, then clipped to [-1, 1]."""

    family: ClassVar[str] = "action_noise"
    stage: ClassVar[str | None] = ACTION_EXPERT

    def action(self, action: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.clip(action + rng.normal(0.0, self.strength, size=action.shape), -1.0, 1.0)


@dataclass
class JointNoise(Perturbation):
    """Gaussian kicks of std ``strength`` (rad) to the seven arm joint angles, mid-episode."""

    family: ClassVar[str] = "joint_noise"
    stage: ClassVar[str | None] = ACTION_EXPERT

    def physics(self, env: MetaWorldTaskEnv, rng: np.random.Generator) -> None:
        idx = env.arm_qpos_idx
        env.data.qpos[idx] += rng.normal(0.0, self.strength, size=idx.shape)
        env.refresh_privileged()


@dataclass
class ImageBlur(Perturbation):
    """Gaussian blur of sigma ``strength`` pixels on every camera image (spatial axes only)."""

    family: ClassVar[str] = "image_blur"
    stage: ClassVar[str | None] = VISION_UPSTREAM

    def image(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        blurred = gaussian_filter(image.astype(np.float32), sigma=(self.strength, self.strength, 0))
        return np.clip(np.rint(blurred), 0, 255).astype(np.uint8)


@dataclass
class CameraShift(Perturbation):
    """Shift every camera's viewpoint by ``strength`` degrees: yaw, plus a tilt of up to half the angle.

    World-fixed cameras orbit a vertical axis through the workspace centre (the scene seen from
    elsewhere); cameras mounted on a moving body (the wrist camera ``gripperPOV``) turn about their own
    mount by the same rotation (a knocked mount), since their pose is relative to that body. The
    direction (left/right) and the tilt are drawn once per episode from the seed.
    """

    family: ClassVar[str] = "camera_shift"
    stage: ClassVar[str | None] = VISION_UPSTREAM
    pivot: tuple[float, float, float] = (0.0, 0.7, 0.0)  # Meta-World's workspace centre, metres
    _angles: tuple[float, float] = field(default=(0.0, 0.0), init=False, repr=False)

    def on_reset(self, env: MetaWorldTaskEnv, seed: int) -> None:
        rng = self.rng(seed, EPISODE_DRAW)
        yaw = self.strength * rng.choice([-1.0, 1.0])
        tilt = self.strength * rng.uniform(-0.5, 0.5)
        self._angles = (np.deg2rad(yaw), np.deg2rad(tilt))

    def camera(self, env: MetaWorldTaskEnv, rng: np.random.Generator) -> None:
        yaw, tilt = self._angles
        rot = _rot_z(yaw) @ _rot_x(tilt)
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, rot.flatten())
        model = env.model
        for cam in env.config.cameras:
            cid = model.camera(cam).id
            if model.cam_mode[cid] == mujoco.mjtCamLight.mjCAMLIGHT_TRACK:
                # Follows a body at a world-frame offset with a constant world orientation (cam_mat0).
                model.cam_mat0[cid] = (rot @ env.nominal_cam_mat0[cid].reshape(3, 3)).ravel()
                continue
            if not env.camera_mounted(cam):  # world-fixed: orbit the workspace centre
                pivot = np.asarray(getattr(env, "camera_pivot", self.pivot))  # the env's own, if it has one
                model.cam_pos[cid] = pivot + rot @ (env.nominal_cam_pos[cid] - pivot)
            out = np.empty(4)
            mujoco.mju_mulQuat(out, q, env.nominal_cam_quat[cid])
            model.cam_quat[cid] = out


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@dataclass
class Combined(Perturbation):
    """Several perturbations at once (``parts``, each with its own strength, schedule and draws):
    :class:`PerturbedEnv` applies the parts, in order, as if it had been given them one by one."""

    parts: tuple[Perturbation, ...] = ()
    family: ClassVar[str] = "combined"

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.parts) < 2 or any(isinstance(p, Combined) for p in self.parts):
            raise ValueError("a Combined perturbation needs at least two parts, none of them Combined")


FAMILIES: dict[str, type[Perturbation]] = {
    cls.family: cls for cls in (Nominal, ActionNoise, JointNoise, ImageBlur, CameraShift)
}
# every family a variant can name
KINDS: dict[str, type[Perturbation]] = {**FAMILIES, **ACTION_DOMAIN, **CORRUPTIONS}


@dataclass(frozen=True)
class VariantSpec:
    """A named variant: its family, schedule and default strength, with per-task overrides where one
    strength cannot serve every task (tuned on the learned policy and the scripted expert)."""

    family: str
    schedule: Schedule
    strength: float
    task_strengths: tuple[tuple[str, float], ...] = ()  # (task, strength) overrides
    parts: tuple[str, ...] = ()  # family "combined": the variants applied together, at their strengths

    def strength_for(self, task: str | None) -> float:
        return self.strength if task is None else dict(self.task_strengths).get(task, self.strength)


_PUSH_ACTION_NOISE = (("push", 0.2),)
_JOINT_JITTER = Schedule(start=10)  # small per-step jitter from step 10 on
_JOINT_KICKS = Schedule(start=20, stop=100, period=25, on=1)  # kicks at steps 20, 45, 70, 95
# The eleven variants of Table 1 plus nominal. Strengths: docs/benchmark.md records how they were tuned.
VARIANTS: dict[str, VariantSpec] = {
    "nominal": VariantSpec("nominal", CONTINUOUS, 0.0),
    # push gets a weaker noise, one its scripted expert still solves (docs/benchmark.md)
    "action_noise/continuous": VariantSpec("action_noise", CONTINUOUS, 0.3, _PUSH_ACTION_NOISE),
    **{
        f"action_noise/intermittent{c}": VariantSpec(
            "action_noise", _intermittent(c), 0.3, _PUSH_ACTION_NOISE
        )
        for c in WINDOW_CUTOFFS
    },
    # Joint noise defeats the scripted expert on the small-object tasks at strengths the learned policy
    # shrugs off (docs/benchmark.md): per-task strengths keep the expert at >= 0.8 everywhere.
    "joint_noise/continuous": VariantSpec(
        "joint_noise",
        _JOINT_JITTER,
        0.01,
        task_strengths=(("pick-place", 0.0015), ("push", 0.002), ("button-press", 0.005)),
    ),
    "joint_noise/intermittent": VariantSpec(
        "joint_noise",
        _JOINT_KICKS,
        0.2,
        task_strengths=(("pick-place", 0.01), ("push", 0.005), ("door-open", 0.03)),
    ),
    "image_blur/continuous": VariantSpec("image_blur", CONTINUOUS, 12.0),
    **{
        f"image_blur/intermittent{c}": VariantSpec("image_blur", _intermittent(c), 12.0)
        for c in WINDOW_CUTOFFS
    },
    "camera_shift/continuous": VariantSpec("camera_shift", CONTINUOUS, 15.0),
}
TABLE1_VARIANTS = tuple(VARIANTS)  # what collection mixes draw from
# Past Table 1 (closed-loop evaluation only): a blur that begins mid-episode, as a lens that fogs or smears;
# its onset step was chosen on probe seeds (docs/benchmark.md)
VARIANTS["image_blur/onset20"] = VariantSpec("image_blur", Schedule(start=20), 12.0)
# The corruption suite (vlashield.envs.corruptions; closed-loop evaluation only): strengths chosen by the
# benchmark's rule on tuning seeds, benchmarks/corruption_strengths.py (docs/benchmark.md has the table)
CORRUPTION_VARIANTS: dict[str, VariantSpec] = {
    "defocus_blur/continuous": VariantSpec("defocus_blur", CONTINUOUS, 24.0),
    "motion_blur/continuous": VariantSpec("motion_blur", CONTINUOUS, 48.0),
    "gaussian_noise/continuous": VariantSpec("gaussian_noise", CONTINUOUS, 80.0),
    "shot_noise/continuous": VariantSpec("shot_noise", CONTINUOUS, 160.0),
    "brightness/continuous": VariantSpec("brightness", CONTINUOUS, 0.3),
    "contrast/continuous": VariantSpec("contrast", CONTINUOUS, 0.7),
    "gamma/continuous": VariantSpec("gamma", CONTINUOUS, 0.5),
    "dim_light/continuous": VariantSpec("dim_light", CONTINUOUS, 0.3),
    "occluder/continuous": VariantSpec("occluder", CONTINUOUS, 0.1),
    "smear/continuous": VariantSpec("smear", CONTINUOUS, 0.15),
    "jpeg/continuous": VariantSpec("jpeg", CONTINUOUS, 97.0),
    "camera_knock/step40": VariantSpec("camera_knock", Schedule(start=40), 20.0),
}
CORRUPTION_VARIANTS |= {
    "combined/defocus_blur+action_noise": VariantSpec(
        "combined", CONTINUOUS, 0.0, parts=("defocus_blur/continuous", "action_noise/continuous")
    ),
    "combined/dim_light+gaussian_noise": VariantSpec(
        "combined", CONTINUOUS, 0.0, parts=("dim_light/continuous", "gaussian_noise/continuous")
    ),
}
VARIANTS |= CORRUPTION_VARIANTS
# Action-expert-domain variants past Table 1 (vlashield.envs.action_domain), where failures are frequent
# and recoverable: state bias and noise at the strengths the benchmark's rule chose on tuning seeds
# (benchmarks/perturbation_strengths.py --suite action_domain; docs/benchmark.md). No severity of the slip
# or the burst keeps the scripted expert at >= 0.8 on pick-place: they default to their grid's middle,
# not chosen by the rule, and no measurement here uses them.
ACTION_DOMAIN_VARIANTS: dict[str, VariantSpec] = {
    "state_bias/continuous": VariantSpec("state_bias", CONTINUOUS, 0.05),
    "state_noise/continuous": VariantSpec("state_noise", CONTINUOUS, 0.05),
    "grasp_slip/continuous": VariantSpec("grasp_slip", CONTINUOUS, 10.0),
    "action_noise/burst20": VariantSpec("action_noise", Schedule(start=20, stop=50), 1.0),
}
VARIANTS |= ACTION_DOMAIN_VARIANTS


# The candidate strengths the benchmark's rule chooses from, per suite (benchmarks/perturbation_strengths.py;
# the rectifier's probes measure at the same severities)
_TABLE1_GRID: dict[str, tuple[float, ...]] = {
    "action_noise/continuous": (0.2, 0.3, 0.4, 0.6),
    "joint_noise/continuous": (0.002, 0.003, 0.005, 0.01),
    "joint_noise/intermittent": (0.03, 0.05, 0.1),
    "image_blur/continuous": (2.0, 4.0, 8.0, 12.0, 16.0),
    "camera_shift/continuous": (5.0, 10.0, 15.0, 20.0),
}
_CORRUPTION_GRID: dict[str, tuple[float, ...]] = {
    "defocus_blur/continuous": (8.0, 16.0, 24.0),  # disk radius px (a disk of radius r has std r / 2)
    "motion_blur/continuous": (16.0, 32.0, 48.0),  # streak length px (std L / sqrt(12))
    "gaussian_noise/continuous": (20.0, 40.0, 80.0),
    "shot_noise/continuous": (40.0, 80.0, 160.0),
    "brightness/continuous": (0.3, 0.5, 0.7),
    "contrast/continuous": (0.3, 0.5, 0.7),
    "gamma/continuous": (0.5, 1.0, 2.0),
    "dim_light/continuous": (0.3, 0.5, 0.7),
    "occluder/continuous": (0.1, 0.2, 0.3),
    "smear/continuous": (0.15, 0.25, 0.35),
    "jpeg/continuous": (80.0, 90.0, 97.0),
    "camera_knock/step40": (5.0, 10.0, 20.0),
    **{name: () for name, spec in CORRUPTION_VARIANTS.items() if spec.parts},
}
_ACTION_DOMAIN_GRID: dict[str, tuple[float, ...]] = {
    "state_bias/continuous": (0.02, 0.05, 0.1),  # offset norm (m)
    "state_noise/continuous": (0.01, 0.02, 0.05),  # std (m)
    "grasp_slip/continuous": (5.0, 10.0, 20.0),  # steps forced open
    "action_noise/burst20": (0.6, 1.0, 1.5),  # std over steps 20-49
}
STRENGTH_GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "table1": _TABLE1_GRID,
    "corruptions": _CORRUPTION_GRID,
    "action_domain": _ACTION_DOMAIN_GRID,
}


def make_variant(name: str, strength: float | None = None, task: str | None = None) -> Perturbation:
    """Build a named variant (``"action_noise/continuous"``) at its default strength for ``task`` (the
    variant's own default when ``task`` is None or has no override); ``strength`` overrides both.

    A bare family name (``"image_blur"``) means its continuous variant. A combination (family
    ``combined``) is its parts at their own strengths for ``task``; it takes no ``strength``.
    """
    if name in KINDS and name != "nominal":
        name = f"{name}/continuous"
    if name not in VARIANTS:
        raise ValueError(f"unknown perturbation variant {name!r}; valid variants: {', '.join(VARIANTS)}")
    spec = VARIANTS[name]
    if spec.parts:
        if strength is not None:
            raise ValueError(f"{name} combines {list(spec.parts)} at their own strengths; it takes none")
        return Combined(strength=0.0, name=name, parts=tuple(make_variant(p, None, task) for p in spec.parts))
    return KINDS[spec.family](
        strength=spec.strength_for(task) if strength is None else strength, schedule=spec.schedule, name=name
    )


@dataclass(frozen=True)
class PerturbedSnapshot:
    env: EnvSnapshot
    seed: int


class PerturbedEnv:
    """Wraps a :class:`MetaWorldTaskEnv` and applies perturbations at their scheduled steps.

    ``info["perturbed"]`` tells whether any perturbation was active at that step, and
    ``info["executed_action"]`` holds the action the simulator actually received.
    """

    def __init__(self, env: MetaWorldTaskEnv, perturbations: Perturbation | list[Perturbation]):
        self.env = env
        given = [perturbations] if isinstance(perturbations, Perturbation) else perturbations
        self.perturbations = [q for p in given for q in (p.parts if isinstance(p, Combined) else (p,))]
        for p in self.perturbations:
            p.schedule.check_horizon(env.max_steps)
        self.seed = 0

    @property
    def name(self) -> str:
        return "+".join(p.name for p in self.perturbations)

    def _observe(self, index: int) -> dict[str, Any]:
        live = [p for p in self.perturbations if p.active(index)]

        def move_cameras() -> None:
            for p in live:
                p.camera(self.env, p.rng(self.seed, index))

        def edit_images(images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
            for p in live:
                rng = p.rng(self.seed, index)
                images = {cam: p.image(img, rng) for cam, img in images.items()}
            return images

        obs = self.env.observe(move_cameras, edit_images)
        for p in live:
            obs["state"] = p.proprio(obs["state"], p.rng(self.seed, index))
        return obs

    def reset(self, seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
        _, info = self.env.reset(seed)
        self.seed = int(seed)
        for p in self.perturbations:
            p.on_reset(self.env, self.seed)
        info["perturbed"] = any(p.active(0) for p in self.perturbations)
        return self._observe(0), info

    def realisation(self) -> dict[str, Any]:
        """What every perturbation draw of this episode is a function of (module doc): the seed, and per
        perturbation its family and fields (the name keys its random stream; strength, schedule). Two
        runs with equal realisations see the same perturbation at every step, whatever they do; the
        pairing check compares them over the whole episode, not only up to where the actions part. As
        JSON values (tuples as lists), so a stored one compares equal to a fresh one."""
        return json_ready({
            "seed": self.seed,
            "perturbations": [{"family": p.family, **dataclasses.asdict(p)} for p in self.perturbations],
        })  # fmt: skip

    def snapshot(self) -> PerturbedSnapshot:
        """The simulator's state and the episode seed: with the seed-keyed draws, all a branch needs."""
        return PerturbedSnapshot(self.env.snapshot(), self.seed)

    def restore(self, snapshot: PerturbedSnapshot) -> dict[str, Any]:
        """Return to ``snapshot`` exactly (perturbation draws are keyed on seed and step, and per-episode
        draws are redrawn from the seed); returns the observation at that step."""
        self.env.restore(snapshot.env)
        self.seed = snapshot.seed
        for p in self.perturbations:
            p.on_reset(self.env, self.seed)
        return self._observe(self.env.t)

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        t = self.env.t
        live = [p for p in self.perturbations if p.active(t)]
        executed = np.asarray(action, dtype=np.float64)
        for p in live:
            executed = p.action(executed, p.rng(self.seed, t))
        reward, info = self.env.advance(executed)
        for p in live:
            p.physics(self.env, p.rng(self.seed, t))
        info = {**info, "perturbed": bool(live), "executed_action": executed}
        obs = self._observe(t + 1)
        return obs, reward, info["success"], self.env.t >= self.env.max_steps, info
