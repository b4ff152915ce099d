"""Policies the shield can wrap, behind one small protocol (see :mod:`vlashield.policies.base`)."""

from vlashield.policies.base import ObservationSpec, Policy, SitePolicy
from vlashield.policies.factory import load_policy
from vlashield.policies.hooked import HookedPolicy
from vlashield.policies.scripted import LiberoBowlExpert, ScriptedExpert, scripted_expert
from vlashield.policies.sites import Capture, HookPoint, SiteSpec

__all__ = [
    "Capture",
    "HookPoint",
    "HookedPolicy",
    "LiberoBowlExpert",
    "ObservationSpec",
    "Policy",
    "ScriptedExpert",
    "SitePolicy",
    "SiteSpec",
    "load_policy",
    "scripted_expert",
]
