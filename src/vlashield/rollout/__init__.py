"""Rollouts: run policies in perturbed environments, label failures, record datasets."""
