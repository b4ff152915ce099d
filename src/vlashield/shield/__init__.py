"""The runtime shield: streaming risk, the gate, the actuators and the fail-safe around a frozen policy.

Three lines of Python::

    policy = load_policy("pretrained")
    shield = load_shield("runs/demo/tuning/shield", policy)  # refuses another policy by name
    action = shield.select_action(obs)                    # after shield.reset(seed), every control step
"""

from vlashield.risk.monitor import RiskMonitor, RiskReading
from vlashield.shield.actuators import ACTUATORS, ActuatorConfig
from vlashield.shield.artifact import (
    build_shield,
    load_shield,
    route_shield,
    save_shield,
    with_value_gate,
    with_view,
)
from vlashield.shield.gate import ForcedGate, GateEvent, ShieldGate, ShieldGateConfig, nominal_floor
from vlashield.shield.routing import DomainRouter, RouterConfig
from vlashield.shield.shield import Shield, ShieldConfig
from vlashield.shield.trace import Mode, StepRecord
from vlashield.shield.value_gate import ValueGate, ValueGateConfig

__all__ = [
    "ACTUATORS",
    "ActuatorConfig",
    "DomainRouter",
    "ForcedGate",
    "GateEvent",
    "Mode",
    "RiskMonitor",
    "RiskReading",
    "RouterConfig",
    "Shield",
    "ShieldConfig",
    "ShieldGate",
    "ShieldGateConfig",
    "StepRecord",
    "ValueGate",
    "ValueGateConfig",
    "build_shield",
    "load_shield",
    "nominal_floor",
    "route_shield",
    "save_shield",
    "with_value_gate",
    "with_view",
]
