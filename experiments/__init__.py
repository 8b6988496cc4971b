"""Runnable experiments: ``python -m experiments.point`` (and cartpole, walker)."""
