"""What one evaluation batch brings back to the host, with and without its rollouts.

``mwcnp_jax.experiment.evaluate.batch_evaluator`` returns per (training seed, target task, evaluation seed)
the methods' returns, episode lengths and physics counts, and, where a figure draws them, the
rollouts (the real adaptation rollout, the imagined ones, each method's first evaluation rollout).
This sizes both from the output's shapes (``jax.eval_shape``: nothing is run) for each
experiment's ``paper`` preset at its ``eval.tasks_per_batch``, 3 training seeds, and for the whole
evaluation (every batch of target tasks in every setting).

    python -m benchmarks.evaluation_output [--quick] [--out DIR]
"""

from __future__ import annotations

import importlib

import jax
import numpy as np

from benchmarks import common
from experiments.cli import default_prng
from mwcnp_jax.config import Stage
from mwcnp_jax.pipeline import batch_evaluator, batch_output_shapes, task_batches
from mwcnp_jax.stage_state import initial_states, seed_keys

SEEDS = (0, 1, 2)


def nbytes(tree) -> int:
    return int(sum(np.prod(leaf.shape) * leaf.dtype.itemsize for leaf in jax.tree_util.tree_leaves(tree)))


def output_bytes(cfg, seeds: tuple[int, ...] = SEEDS) -> dict:
    """Bytes of one batch's output of ``cfg``'s evaluation, with and without rollouts, and how
    many batches the evaluation has (target-task batches x settings)."""
    env = cfg.env
    size, batches = task_batches(len(env.target_task_ids), cfg.eval.tasks_per_batch)
    meta_state, cnp_state = jax.eval_shape(lambda: initial_states(env, cfg.norml, cfg.cnp, seeds))
    evaluate = batch_evaluator(env, cfg.norml, cfg.cnp, cfg.eval, len(seeds))
    shapes = batch_output_shapes(
        evaluate, meta_state.params, cnp_state.model, seed_keys(seeds, Stage.EVALUATE), size
    )
    return {
        "tasks_per_batch": size,
        "batches": len(batches) * len(cfg.spec.settings),
        "with_rollouts": nbytes(shapes),
        "without": nbytes(shapes.without_rollouts()),
    }


def run(quick: bool, out) -> dict:
    names = ("point", "cartpole") if quick else ("point", "cartpole", "walker")
    records = []
    for name in names:
        cfg = importlib.import_module(f"experiments.{name}").PRESETS["paper"]
        with default_prng(cfg.prng_impl):  # the run's PRNG: its keys' shapes
            records.append({"experiment": name, **output_bytes(cfg)})
    mib = lambda n: f"{n / 2**20:.2f} MiB"
    rows = [
        [
            r["experiment"],
            r["tasks_per_batch"],
            r["batches"],
            mib(r["with_rollouts"]),
            f"{r['without'] / 2**10:.1f} KiB",
            mib(r["with_rollouts"] * r["batches"]),
            f"{r['without'] * r['batches'] / 2**10:.1f} KiB",
        ]
        for r in records
    ]
    table = common.print_table(
        f"Evaluation output on the host, paper presets, {len(SEEDS)} training seeds",
        [
            "experiment",
            "tasks / batch",
            "batches",
            "batch, rollouts",
            "batch, none",
            "all, rollouts",
            "all, none",
        ],
        rows,
    )
    record = {"rows": records, "table": table}
    common.write_record(out, "evaluation_output", record, quick)
    return record


if __name__ == "__main__":
    common.main(run, __doc__.splitlines()[0])
