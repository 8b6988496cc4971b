"""Records and run configs written by earlier versions, upgraded to the current shape where
they are read, so every reader sees one shape.

A key an earlier version did not write is added with the value that says "not recorded":
``None`` for a count or interval that was not taken, ``{}`` for a config section whose every
field was at its default. The paired differences an earlier record lacks are computed from its
rows (:func:`mwcnp_jax.results.record.paired_rows`).
"""

from __future__ import annotations

from mwcnp_jax.results.record import paired_rows

ROW_KEYS = ("per_task_std", "n_train_seeds", "per_train_seed_mean", "mean_ci95", "diverged_steps", "real_steps")
"""Keys of a ``results.json`` row that earlier versions did not write (``None`` there)."""



def upgrade_results(record: dict) -> dict:
    """A ``results.json`` record (checked against ``schemas.RESULTS``) in the current shape
    (:mod:`mwcnp_jax.results.record`): rows with every key of :data:`ROW_KEYS`, and ``paired``,
    ``physics``, ``convergence`` and ``episode_length_per_task``. A new dict; ``record`` is left
    as it is."""
    rows = [{**dict.fromkeys(ROW_KEYS), **row} for row in record["rows"]]
    upgraded = {
        "episode_length_per_task": {},
        "physics": {"meta_train": None, "evaluation": None},
        "convergence": None,
        **record,
        "rows": rows,
    }
    if "paired" not in upgraded:
        upgraded["paired"] = paired_rows(upgraded)
    return upgraded


def upgrade_config(record: dict) -> dict:
    """A run's ``config.json`` record with the entries earlier versions did not write, as those
    runs ran: ``eval`` (every field at its default: ``{}``) and ``prng_impl`` (the default). A new
    dict; ``record`` is left as it is."""
    from mwcnp_jax.config import ExperimentConfig

    return {"eval": {}, "prng_impl": ExperimentConfig.prng_impl, **record}
