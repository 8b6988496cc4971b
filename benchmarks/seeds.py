"""N seeds trained together against N separate runs: one chunk of NoRML meta-training and one of
CNP training (point agent, reference config), for N = 1, 2, 4, 8.

"Together" is one jitted ``vmap`` over the seed axis of ``MetaTrainer.run`` / ``CNPTrainer.run``
(what ``--seeds N`` runs); "separate" calls the single-seed jitted function N times in a row
(what N runs of the experiment would do, without their start-up and compile). Both are timed in
the same process after compiling.

    python -m benchmarks.seeds [--quick] [--out DIR]
"""

from __future__ import annotations

import operator

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer, fit_normalizer, to_device_dataset
from mwcnp_jax.envs.point import PointEnv
from mwcnp_jax.norml import REFERENCE_CONFIGS, MetaTrainer


def _per_seed(states, keys) -> list[tuple]:
    """Each seed's own (state, key), sliced and on the device before any timing, as N separate
    runs would start from their own state."""
    n_seeds = keys.shape[0]
    pairs = [(jax.tree_util.tree_map(operator.itemgetter(i), states), keys[i]) for i in range(n_seeds)]
    return common.block(pairs)


def _meta(n_seeds: int, n_iterations: int, repeats: int) -> dict:
    trainer = MetaTrainer(PointEnv(), REFERENCE_CONFIGS["point_norml"])
    keys = jax.random.split(jax.random.PRNGKey(0), n_seeds)
    states = jax.vmap(trainer.init)(keys)
    together = jax.jit(jax.vmap(lambda s, k: trainer.run(s, k, n_iterations)))
    single = jax.jit(lambda s, k: trainer.run(s, k, n_iterations))
    separate_args = _per_seed(states, keys)
    return {
        "together": common.time_call(lambda: together(states, keys), repeats),
        "separate": common.time_call(lambda: [single(s, k) for s, k in separate_args], repeats),
    }


def _cnp(n_seeds: int, n_steps: int, repeats: int) -> dict:
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((256, 500, 2)).astype(np.float32)
    action = rng.uniform(-1, 1, (256, 500, 2)).astype(np.float32)
    next_obs = obs + 0.1 * action
    mask = np.ones((256, 500), bool)
    data = to_device_dataset(obs, action, next_obs, mask)
    trainer = CNPTrainer(CNP(2, 2, CNPConfig(max_context=10, n_targets=32, batch_tasks=64)))
    normalizer = fit_normalizer(obs, action, next_obs, mask)
    keys = jax.random.split(jax.random.PRNGKey(1), n_seeds)
    states = jax.vmap(lambda k: trainer.init(k, normalizer))(keys)
    stacked = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n_seeds), data)
    together = jax.jit(jax.vmap(lambda s, k, d: trainer.run(s, k, d, n_steps)))
    single = jax.jit(lambda s, k: trainer.run(s, k, data, n_steps))
    separate_args = _per_seed(states, keys)
    return {
        "together": common.time_call(lambda: together(states, keys, stacked), repeats),
        "separate": common.time_call(lambda: [single(s, k) for s, k in separate_args], repeats),
    }


def run(quick: bool = False, out=common.DEFAULT_OUT) -> dict:
    """Measure every (stage, N); the record is rewritten after each, so a cut-off run keeps its
    rows. The largest N of each stage is measured right after N = 1."""
    seed_counts = (2,) if quick else (1, 2, 4, 8)
    n_iterations, n_steps, repeats = (2, 20, 1) if quick else (20, 200, 3)
    order = tuple(dict.fromkeys((seed_counts[0], seed_counts[-1], *seed_counts[1:-1])))
    stages = (("meta-train", _meta, n_iterations), ("cnp", _cnp, n_steps))
    records = []
    for n_seeds in order:
        for stage, measure, work in stages:
            timing = measure(n_seeds, work, repeats)
            together, separate = timing["together"]["median_s"], timing["separate"]["median_s"]
            records.append(
                {"stage": stage, "n_seeds": n_seeds, "work": work, **timing, "speedup": separate / together}
            )
            print(
                f"[seeds] {stage}, {n_seeds} seeds: together {common.fmt_s(together)}, "
                f"separate {common.fmt_s(separate)}",
                flush=True,
            )
            common.write_record(out, "seeds", {"rows": records, "complete": False}, quick)
    records.sort(key=lambda r: ([s[0] for s in stages].index(r["stage"]), r["n_seeds"]))
    rows = [
        [
            r["stage"],
            r["n_seeds"],
            r["work"],
            common.fmt_s(r["together"]["median_s"]),
            common.fmt_s(r["separate"]["median_s"]),
            f"{r['speedup']:.2f}x",
        ]
        for r in records
    ]
    table = common.print_table(
        "N seeds together (one vmap) vs N separate runs",
        ["stage", "seeds", "iterations / steps", "together", "separate", "speed-up"],
        rows,
    )
    record = {"rows": records, "complete": True, "table": table}
    common.write_record(out, "seeds", record, quick)
    return record


if __name__ == "__main__":
    common.main(run, __doc__.splitlines()[0])
