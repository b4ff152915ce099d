"""Policies the shield can wrap, behind one small protocol (see :mod:`vlashield.policies.base`)."""

from vlashield.policies.base import ObservationSpec, Policy, SitePolicy
from vlashield.policies.factory import load_policy
from vlashield.policies.hooked import HookedPolicy
from vlashield.policies.scripted import ScriptedExpert
from vlashield.policies.sites import Capture, HookPoint, SiteSpec

__all__ = [
    "Capture",
    "HookPoint",
    "HookedPolicy",
    "ObservationSpec",
    "Policy",
    "ScriptedExpert",
    "SitePolicy",
    "SiteSpec",
    "load_policy",
]
