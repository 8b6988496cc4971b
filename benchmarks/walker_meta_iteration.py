"""One Walker NoRML meta-iteration (the preset's 40 tasks x 25 rollouts, both phases, the
second-order outer gradient and Adam) at horizons 200 and 1000, for 1 and 3 training seeds
vmapped together (what ``--seeds 3`` runs), on the backend ``auto`` picks or the one named.

    python -m benchmarks.walker_meta_iteration [--quick] [--out DIR] [--backend mjx|warp|mujoco]
        [--horizons 200 1000] [--seeds 1 3] [--tag NAME]

The record is ``walker_meta_iteration[_<backend>][_<tag>]_<jax backend>.json`` (no backend infix
for ``auto``); ``--tag`` keeps apart records of the same code under other settings (for example
``XLA_FLAGS``, which the record's ``environment`` entry names).

The estimate printed beside each row is the meta-training time of the preset's 200 iterations.
"""

from __future__ import annotations

import dataclasses
import os

import jax

from benchmarks import common
from experiments.walker import PRESETS
from mwcnp_jax.envs.walker import BACKENDS
from mwcnp_jax.norml import MetaTrainer


def _iteration(
    horizon: int,
    n_seeds: int,
    tasks: int,
    rollouts: int,
    repeats: int,
    backend: common.WalkerBackend = "auto",
) -> dict:
    preset = PRESETS["paper"]
    env = dataclasses.replace(preset.env, horizon=horizon, backend=backend)
    cfg = dataclasses.replace(preset.norml, tasks_per_iteration=tasks, rollouts_per_task=rollouts)
    trainer = MetaTrainer(env, cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), n_seeds)
    states = common.block(jax.vmap(trainer.init)(keys))
    step = jax.jit(jax.vmap(lambda s, k: trainer.step(s, k)[:2]))  # the dataset log is left out
    timing = common.time_call(lambda: step(states, keys), repeats)
    return {"backend": env.resolved_backend, **timing}


def run(
    quick: bool = False,
    out=common.DEFAULT_OUT,
    backend: common.WalkerBackend = "auto",
    horizons: tuple[int, ...] | None = None,
    seed_counts: tuple[int, ...] = (1, 3),
    tag: str | None = None,
) -> dict:
    """Every (horizon, seeds); the record is rewritten after each row, so a cut-off run keeps them."""
    tasks, rollouts = (
        (4, 4)
        if quick
        else (PRESETS["paper"].norml.tasks_per_iteration, PRESETS["paper"].norml.rollouts_per_task)
    )
    horizons = horizons or ((20, 50) if quick else (200, 1000))
    repeats = 2 if quick else 3
    name = "_".join(
        ["walker_meta_iteration", *([backend] if backend != "auto" else []), *([tag] if tag else [])]
    )
    n_iterations = PRESETS["paper"].norml.n_iterations
    environment = {k: os.environ[k] for k in ("XLA_FLAGS",) if k in os.environ}
    records = []
    for horizon in horizons:
        for n_seeds in seed_counts:
            timing = _iteration(horizon, n_seeds, tasks, rollouts, repeats, backend)
            records.append(
                {"horizon": horizon, "n_seeds": n_seeds, "tasks": tasks, "rollouts": rollouts, **timing}
            )
            print(
                f"[walker_meta_iteration] h{horizon}, {n_seeds} seeds: {common.fmt_s(timing['median_s'])}",
                flush=True,
            )
            common.write_record(
                out, name, {"rows": records, "complete": False, "environment": environment}, quick
            )
    rows = [
        [
            r["horizon"],
            r["n_seeds"],
            f"{r['tasks']} x {r['rollouts']}",
            r["backend"],
            common.fmt_s(r["median_s"]),
            common.fmt_s(r["median_s"] * n_iterations),
        ]
        for r in records
    ]
    table = common.print_table(
        "Walker meta-iteration (both phases, 2nd-order update)",
        [
            "horizon",
            "seeds",
            "tasks x rollouts",
            "backend",
            "median / iteration",
            f"x {n_iterations} iterations",
        ],
        rows,
    )
    record = {
        "rows": records,
        "complete": True,
        "table": table,
        "environment": environment,
    }
    common.write_record(out, name, record, quick)
    return record


if __name__ == "__main__":
    parser = common.parser(__doc__.splitlines()[0])
    parser.add_argument("--backend", default="auto", choices=BACKENDS)
    parser.add_argument("--horizons", type=int, nargs="+", help="default 200 1000 (quick: 20 50)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 3], help="seed counts")
    parser.add_argument("--tag", help="a name for the record of a variant setting")
    args = parser.parse_args()
    run(args.quick, args.out, args.backend, tuple(args.horizons or ()), tuple(args.seeds), args.tag)
