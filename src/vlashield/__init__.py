"""vla-shield: an inference-time activation shield for frozen vision-language-action policies.

Data flows one way: envs + policies -> rollout (+ training) -> risk -> correction (+ rectification) ->
recovery -> shield -> evaluation -> report -> pipeline -> cli, on a ground floor of config, io, stats,
seeds and layout (tests/test_layering.py).
"""

__version__ = "0.1.0"
