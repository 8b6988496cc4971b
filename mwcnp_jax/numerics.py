"""Small numerical helpers shared by the trainers and losses."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``values`` over entries where ``mask``; 0 when nothing is masked in."""
    total = jnp.sum(jnp.where(mask, values, 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1)


def all_finite(tree) -> jax.Array:
    """``[]`` bool: every leaf of ``tree`` is finite everywhere."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]))


def keep_if(condition: jax.Array, new, old):
    """``new`` where ``condition`` else ``old``, leaf by leaf (a guarded update)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(condition, a, b), new, old)
