"""Evaluation: success rates with confidence intervals (paired closed-loop runs land here later)."""

from vlashield.evaluation.stats import SuccessRate, wilson_interval

__all__ = ["SuccessRate", "wilson_interval"]
