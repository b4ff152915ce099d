"""Embedded benchmark: Meta-World tasks rendered on the CPU, with the paper's perturbation suite and
the corruption suite (closed-loop evaluation only) and action-expert-domain variants past Table 1.

Importing this package selects a headless GL backend (egl, else osmesa) before MuJoCo loads.
"""

from vlashield.envs.rendering import RenderBackendError, ensure_gl_backend

GL_BACKEND = ensure_gl_backend()

from vlashield.envs.metaworld_env import EnvConfig, EnvSnapshot, MetaWorldTaskEnv, PhysicsSignals  # noqa: E402
from vlashield.envs.perturbations import (  # noqa: E402
    ACTION_DOMAIN_VARIANTS,
    CORRUPTION_VARIANTS,
    FAMILIES,
    KINDS,
    TABLE1_VARIANTS,
    VARIANTS,
    Perturbation,
    PerturbedEnv,
    Schedule,
    make_variant,
)
from vlashield.envs.tasks import DEFAULT_TASKS, TASKS, TaskSpec, get_task  # noqa: E402

__all__ = [
    "ACTION_DOMAIN_VARIANTS",
    "CORRUPTION_VARIANTS",
    "DEFAULT_TASKS",
    "FAMILIES",
    "GL_BACKEND",
    "KINDS",
    "TABLE1_VARIANTS",
    "TASKS",
    "VARIANTS",
    "EnvConfig",
    "EnvSnapshot",
    "MetaWorldTaskEnv",
    "Perturbation",
    "PerturbedEnv",
    "PhysicsSignals",
    "RenderBackendError",
    "Schedule",
    "TaskSpec",
    "ensure_gl_backend",
    "get_task",
    "make_variant",
]
