"""``benchmarks.evaluation_output``: the bytes one evaluation batch brings to the host, from the
evaluator's output shapes (nothing runs)."""

import json
import math

import jax
import pytest

from benchmarks import evaluation_output
from experiments import point
from mwcnp_jax.methods import METHODS


@pytest.mark.slow
def test_batch_output_is_sized_from_the_evaluators_shapes(tmp_path):
    before = jax.config.jax_default_prng_impl
    record = evaluation_output.run(quick=True, out=tmp_path)
    assert jax.config.jax_default_prng_impl == before  # the presets' PRNG only inside the run

    rows = {row["experiment"]: row for row in record["rows"]}
    assert set(rows) == {"point", "cartpole"}
    cfg = point.PRESETS["paper"]
    row = rows["point"]
    n_targets = len(cfg.env.target_task_ids)
    assert row["tasks_per_batch"] == min(cfg.eval.tasks_per_batch, n_targets)
    assert row["batches"] == math.ceil(n_targets / row["tasks_per_batch"]) * len(cfg.spec.settings)
    # Without rollouts, per (training seed, target task, evaluation seed): a float32 return per
    # method, two float32 episode lengths (real, imagined), and int32 (diverged, steps) counts for
    # the adaptation rollouts and each method's.
    per_task_seed = 4 * len(METHODS) + 4 * 2 + 4 * 2 * (1 + len(METHODS))
    n = len(evaluation_output.SEEDS) * row["tasks_per_batch"] * cfg.eval.n_seeds
    assert row["without"] == n * per_task_seed
    assert row["with_rollouts"] > 10 * row["without"]

    (written,) = tmp_path.glob("evaluation_output_quick_*.json")
    saved = json.loads(written.read_text())
    assert saved["quick"] is True and saved["rows"] == record["rows"]
