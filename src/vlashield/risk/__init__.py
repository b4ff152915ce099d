"""Phase 1: reading failure from frozen activations - probes, the risk head, calibration, the gate."""

from vlashield.risk.calibration import TemperatureScaler
from vlashield.risk.data import StepData, load_split, window_indices
from vlashield.risk.gate import GateConfig, HysteresisGate
from vlashield.risk.model import RiskHead, RiskHeadConfig
from vlashield.risk.training import RiskTrainConfig, load_risk_head, predict, train_risk_head

__all__ = [
    "GateConfig",
    "HysteresisGate",
    "RiskHead",
    "RiskHeadConfig",
    "RiskTrainConfig",
    "StepData",
    "TemperatureScaler",
    "load_risk_head",
    "load_split",
    "predict",
    "train_risk_head",
    "window_indices",
]
