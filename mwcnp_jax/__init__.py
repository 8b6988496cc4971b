"""mwcnp_jax: Meta-World Conditional Neural Processes with NoRML, in pure JAX.

The public pieces are pure functions and frozen dataclasses that compose under ``jit``, ``vmap``
and ``grad``: environments (:mod:`mwcnp_jax.envs`), rollouts, NoRML meta-training, the CNP world
model, and test-time adaptation.
"""

__version__ = "0.1.0"  # the one place the version is set (pyproject.toml reads it)

from mwcnp_jax.adapt import EvalConfig, Evaluator
from mwcnp_jax.cnp import (
    CNP,
    CNPConfig,
    CNPModel,
    CNPTrainer,
    ContextBatch,
    fit_normalizer,
    to_device_dataset,
)
from mwcnp_jax.data import DatasetError, DatasetWriter, OfflineDataset, load_dataset
from mwcnp_jax.envs import ENV_NAMES, Environment, StepResult, make
from mwcnp_jax.methods import METHODS, Method
from mwcnp_jax.norml import (
    REFERENCE_CONFIGS,
    MetaParams,
    MetaTrainer,
    MetaTrainState,
    NormlConfig,
    inner_update,
    make_networks,
    outer_loss,
)
from mwcnp_jax.rollout import Transition, batched_real_rollouts, imagined_rollout, real_rollout, unroll
from mwcnp_jax.runs import Run, load_run

__all__ = [
    "CNP",
    "CNPConfig",
    "CNPModel",
    "CNPTrainer",
    "ContextBatch",
    "DatasetError",
    "DatasetWriter",
    "ENV_NAMES",
    "Environment",
    "EvalConfig",
    "METHODS",
    "Method",
    "MetaParams",
    "MetaTrainState",
    "MetaTrainer",
    "NormlConfig",
    "OfflineDataset",
    "REFERENCE_CONFIGS",
    "StepResult",
    "Transition",
    "batched_real_rollouts",
    "Evaluator",
    "fit_normalizer",
    "imagined_rollout",
    "inner_update",
    "load_dataset",
    "make",
    "make_networks",
    "outer_loss",
    "real_rollout",
    "to_device_dataset",
    "unroll",
    "Run",
    "load_run",
]
