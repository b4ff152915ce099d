"""The embedded benchmark's task suite: five Meta-World v3 tasks standing in for the paper's tasks 0-4.

Why these five (see docs/benchmark.md): each is solved by Meta-World's scripted expert, each can be
learned from images by a small policy, and together they cover the failure surfaces of the paper's
Table 1: a liftable object that can be dropped (pick-place), a small object whose position must be read
from pixels so blur and viewpoint hurt (push, pick-place), and large articulated fixtures whose handles
must be reached precisely (drawer-open, door-open, button-press), where action and joint noise cause
misaligned contacts and collisions with the fixture. Reach is left out: its only target is a 1-3 pixel
marker and a fixed view cannot resolve its depth, so even the nominal policy fails for reasons the
shield cannot fix.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "DEFAULT_TASKS",
    "LIBERO_HORIZONS",
    "TASKS",
    "TaskSpec",
    "canonical_task",
    "expand_tasks",
    "get_task",
    "is_libero",
    "task_liftable",
]

# LIBERO suites (vlashield.envs.libero_env): a task is named ``<suite>/<index>``; horizons as LeRobot's
LIBERO_HORIZONS = {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
LIBERO_TASKS_PER_SUITE = 10


@dataclass(frozen=True)
class TaskSpec:
    """Static description of one benchmark task."""

    name: str  # short name used everywhere in vla-shield ("pick-place")
    env_name: str  # Meta-World v3 environment name ("pick-place-v3")
    instructions: tuple[str, ...]  # first is canonical, the rest are paraphrases
    max_steps: int  # control steps per episode (the horizon)
    object_bodies: tuple[str, ...]  # MuJoCo bodies the robot is meant to manipulate
    fixture_bodies: tuple[str, ...] = ()  # static task bodies (cases, frames): hitting them is a collision
    liftable: bool = False  # the object can be lifted, so it can be dropped
    # Rendered radius of the goal marker (m; a site, no physics). Meta-World draws it at 0.02 m, 2-3 px in
    # a 96 px scene view; where the marker is the only cue to the goal (a free point on the table or in
    # the air) it is drawn larger so a pixel policy can read it. None keeps Meta-World's marker.
    goal_marker_radius: float | None = None


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            name="pick-place",
            env_name="pick-place-v3",
            instructions=(
                "pick up the puck and place it at the goal",
                "grasp the puck and move it to the target",
                "lift the puck and put it on the goal position",
            ),
            max_steps=200,
            object_bodies=("obj",),
            liftable=True,
            goal_marker_radius=0.04,
        ),
        TaskSpec(
            name="push",
            env_name="push-v3",
            instructions=(
                "push the puck to the goal",
                "slide the puck over to the target",
                "move the puck to the goal by pushing it",
            ),
            max_steps=200,
            object_bodies=("obj",),
            goal_marker_radius=0.04,
        ),
        TaskSpec(
            name="drawer-open",
            env_name="drawer-open-v3",
            instructions=(
                "open the drawer",
                "pull the drawer open",
                "grab the drawer handle and pull it out",
            ),
            max_steps=200,
            object_bodies=("drawer_link",),
            fixture_bodies=("drawer", "drawercase_link"),
        ),
        TaskSpec(
            name="door-open",
            env_name="door-open-v3",
            instructions=(
                "open the door",
                "swing the door open by its handle",
                "pull the door handle to open the door",
            ),
            max_steps=200,
            object_bodies=("door_link",),
            fixture_bodies=("door", "doorlockB"),
        ),
        TaskSpec(
            name="button-press",
            env_name="button-press-v3",
            instructions=(
                "press the button",
                "push the red button in",
                "press the button on the box",
            ),
            max_steps=200,
            object_bodies=("button",),
            fixture_bodies=("box", "buttonbox"),
        ),
    )
}

DEFAULT_TASKS: tuple[str, ...] = ("pick-place", "push", "drawer-open", "door-open", "button-press")


def get_task(name: str) -> TaskSpec:
    """Look a task up by its short name (``"push"``) or Meta-World name (``"push-v3"``)."""
    short = name.removesuffix("-v3")
    if short not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[short]


def is_libero(name: str) -> bool:
    """Is ``name`` a LIBERO task (``libero_spatial/3``) rather than a Meta-World one?"""
    return name.split("/")[0] in LIBERO_HORIZONS


def canonical_task(name: str) -> str:
    """The name vla-shield stores for a task: Meta-World's short name, or ``<suite>/<index>``."""
    if not is_libero(name):
        return get_task(name).name
    suite, _, index = name.partition("/")
    if not index.isdigit() or int(index) >= LIBERO_TASKS_PER_SUITE:
        raise ValueError(
            f"LIBERO tasks are named <suite>/<index>, index 0-{LIBERO_TASKS_PER_SUITE - 1}, got {name!r}"
        )
    return f"{suite}/{int(index)}"


def expand_tasks(names: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Canonical task names, a bare LIBERO suite (``libero_spatial``) standing for all its tasks."""
    out: list[str] = []
    for name in names:
        if name in LIBERO_HORIZONS:
            out += [f"{name}/{i}" for i in range(LIBERO_TASKS_PER_SUITE)]
        else:
            out.append(canonical_task(name))
    return tuple(out)


def task_liftable(name: str) -> bool:
    """Can the task's object be lifted (so dropped)? LIBERO's pick-and-place tasks: yes."""
    return True if is_libero(name) else get_task(name).liftable
