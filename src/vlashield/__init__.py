"""vla-shield: an inference-time activation shield for frozen vision-language-action policies.

Pipeline (one folder per stage): envs + policies -> rollout -> risk -> correction -> shield ->
evaluation -> report.
"""

__version__ = "0.1.0"
