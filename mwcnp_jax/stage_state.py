"""Moved to :mod:`mwcnp_jax.experiment.state` (and ``stage_chunks`` to
:mod:`mwcnp_jax.experiment.stages`); these names stay importable from here."""

from mwcnp_jax.experiment.stages import stage_chunks
from mwcnp_jax.experiment.state import (
    checkpoint_meta,
    finished_checkpoint,
    fold_all,
    initial_cnp_state,
    initial_meta_state,
    initial_states,
    load_finished_checkpoints,
    seed_keys,
    seed_map,
)

__all__ = [
    "checkpoint_meta",
    "finished_checkpoint",
    "fold_all",
    "initial_cnp_state",
    "initial_meta_state",
    "initial_states",
    "load_finished_checkpoints",
    "seed_keys",
    "seed_map",
    "stage_chunks",
]
