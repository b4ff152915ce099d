"""Evaluation: the shield against the matched unshielded policy in closed loop (paired runs), its
counterfactual branches, the tuning of candidate shields and the policy's own success rates."""
