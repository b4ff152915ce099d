"""Policies the shield can wrap, behind one small protocol (see :mod:`vlashield.policies.base`)."""

from vlashield.policies.base import Policy
from vlashield.policies.scripted import ScriptedExpert

__all__ = ["Policy", "ScriptedExpert"]
