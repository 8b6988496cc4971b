"""Shared fixtures: tiny configs, and compiled functions built once per test session."""

from __future__ import annotations

import dataclasses

import jax
import pytest

from mwcnp_jax.envs.point import PointEnv
from mwcnp_jax.norml import REFERENCE_CONFIGS, MetaTrainer


@pytest.fixture(scope="session")
def point_env() -> PointEnv:
    return PointEnv()


@pytest.fixture(scope="session")
def tiny_norml():
    return dataclasses.replace(REFERENCE_CONFIGS["point_norml"], n_iterations=20,
                               tasks_per_iteration=3, rollouts_per_task=4)


@pytest.fixture(scope="session")
def point_trainer(point_env, tiny_norml) -> MetaTrainer:
    return MetaTrainer(point_env, tiny_norml)


@pytest.fixture(scope="session")
def trained_state(point_trainer):
    """A meta-train state after 20 tiny iterations, and the logged task batches."""
    run = jax.jit(point_trainer.run, static_argnums=2)
    state = point_trainer.init(jax.random.PRNGKey(0))
    return run(state, jax.random.PRNGKey(1), 20)
