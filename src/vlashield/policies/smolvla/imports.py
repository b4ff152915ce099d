"""LeRobot, imported lazily and checked: the supported range, and the one known clash with a CPU torch.

``require_lerobot()`` is called by everything in this package before it touches lerobot. It raises an
ImportError that says what to install when lerobot is missing or outside :data:`LEROBOT_RANGE` (0.4.4 is
the newest release for Python 3.11; 0.5-0.6 need Python 3.12 and keep the SmolVLA module paths, config
fields and processor factory the adapter uses).

PyPI's torchvision fails to import beside a torch it was not built with ("operator torchvision::nms does
not exist"), and lerobot's configs import torchvision. When, and only when, that happens, the two operator
schemas are declared so the import succeeds; SmolVLA never calls torchvision's compiled operators.
"""

from __future__ import annotations

import sys
from importlib import metadata
from typing import Any

from packaging.specifiers import SpecifierSet
from packaging.version import Version

__all__ = ["LEROBOT_RANGE", "require_lerobot"]

LEROBOT_RANGE = SpecifierSet(">=0.4.4,<0.7")
INSTALL_HINT = (
    "install it with `pip install 'vla-shield[lerobot]'` (docs/lerobot.md says how on "
    "Python 3.11 with a CPU torch)"
)
_torchvision_schemas: list[Any] = []  # keeps the torch.library fragment alive (it unregisters when freed)


def require_lerobot() -> str:
    """Check lerobot is importable and in :data:`LEROBOT_RANGE`; returns its version."""
    try:
        version = metadata.version("lerobot")
    except metadata.PackageNotFoundError:
        raise ImportError(f"SmolVLA needs LeRobot, which is not installed: {INSTALL_HINT}") from None
    if Version(version) not in LEROBOT_RANGE:
        raise ImportError(
            f"lerobot {version} is not supported (vla-shield needs lerobot{LEROBOT_RANGE}); {INSTALL_HINT}"
        )
    _import_torchvision()
    try:
        import lerobot.policies.smolvla.modeling_smolvla  # noqa: F401
    except ImportError as err:
        raise ImportError(
            f"lerobot {version} is installed but SmolVLA does not import ({err}); {INSTALL_HINT}"
        ) from err
    return version


def _import_torchvision() -> None:
    try:
        import torchvision
    except ModuleNotFoundError:
        return  # lerobot will say so itself if it needs it
    except RuntimeError as err:
        if "torchvision::nms" not in str(err):
            raise
        import torch

        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        schemas = torch.library.Library("torchvision", "FRAGMENT")
        schemas.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        schemas.define("qnms(Tensor qdets, Tensor scores, float iou_threshold) -> Tensor")
        _torchvision_schemas.append(schemas)
        import torchvision  # noqa: F401
