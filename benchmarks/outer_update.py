"""The cost of several clipped outer epochs, and wall-clock time to a post-update return.

Per environment (point, cart-pole at its reference setup), one jitted ``MetaTrainer.step`` with
``norml.outer_epochs`` K = 1 (the reference update) and K = 3 and 5, measured one after another in
this process at the experiment's sizes (``--quick``: fewer tasks and rollouts); the table gives
each K's time per iteration and its ratio to K = 1.

With ``--runs RUN [RUN ...]`` it also reads finished runs' ``logs/meta_train.jsonl`` (or
``logs/learning_curve.jsonl``): the meta-training seconds (the chunk rows' ``seconds``, summed)
until the mean post-update return over the run's seeds first reaches ``--target`` (or never).

    python -m benchmarks.outer_update [--quick] [--out DIR] [--runs RUN ...] [--target R]
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from benchmarks import common
from mwcnp_jax.convergence import read_meta_train_log
from mwcnp_jax.envs.cartpole import CartpoleEnv
from mwcnp_jax.envs.point import PointEnv
from mwcnp_jax.norml import REFERENCE_CONFIGS, MetaTrainer

EPOCHS = (1, 3, 5)


def environments(quick: bool) -> dict:
    """name -> (env, NoRML config at the measured size)."""
    cartpole = dataclasses.replace(REFERENCE_CONFIGS["cartpole_norml"], sampler="window")
    point = REFERENCE_CONFIGS["point_norml"]
    if quick:
        point = dataclasses.replace(point, tasks_per_iteration=4, rollouts_per_task=5)
        cartpole = dataclasses.replace(cartpole, tasks_per_iteration=2, rollouts_per_task=2)
    return {
        "point": (PointEnv(), point),
        "cartpole": (
            CartpoleEnv(observation="reference", failure_reward=0.0, horizon=100 if quick else 500),
            cartpole,
        ),
    }


def time_iteration(env, cfg, repeats: int) -> dict:
    """Compile and time one jitted meta-iteration of ``cfg``."""
    trainer = MetaTrainer(env, cfg)
    state = trainer.init(jax.random.PRNGKey(0))
    step = jax.jit(trainer.step)
    key = jax.random.PRNGKey(1)
    return common.time_call(lambda: step(state, key)[0], repeats)


def time_to_return(run: Path, target: float) -> dict:
    """Meta-training seconds of ``run`` until its seed-mean post-update return reaches ``target``."""
    per_iteration, chunks = read_meta_train_log(run)
    chunk_iterations = json.loads((run / "config.json").read_text())["meta_chunk_iterations"]
    seconds = np.cumsum([c["seconds"] for c in chunks])
    by_iteration: dict[int, list[float]] = {}
    for r in per_iteration:
        by_iteration.setdefault(r["iteration"], []).append(r["post_update_return"])
    for iteration in sorted(by_iteration):
        if np.mean(by_iteration[iteration]) >= target:
            chunk = min(iteration // chunk_iterations, len(seconds) - 1)
            return {"run": str(run), "iteration": iteration, "seconds": float(seconds[chunk])}
    return {"run": str(run), "iteration": None, "seconds": None, "total_seconds": float(seconds[-1])}


def run(
    quick: bool = False, out=common.DEFAULT_OUT, runs: tuple[Path, ...] = (), target: float = 200.0
) -> dict:
    repeats = 2 if quick else 5
    rows, table = [], []
    for name, (env, base) in environments(quick).items():
        reference = None
        for epochs in EPOCHS:
            timing = time_iteration(env, dataclasses.replace(base, outer_epochs=epochs), repeats)
            reference = reference or timing["median_s"]
            rows.append(
                {"env": name, "outer_epochs": epochs, **timing, "ratio_to_k1": timing["median_s"] / reference}
            )
            table.append(
                [name, epochs, common.fmt_s(timing["median_s"]), f"{timing['median_s'] / reference:.2f}x"]
            )
            common.write_record(out, "outer_update", {"rows": rows, "complete": False}, quick)
    common.print_table(
        "One meta-iteration per outer epoch count", ["env", "K", "time / iteration", "vs K = 1"], table
    )
    reached = [time_to_return(Path(r), target) for r in runs]
    if reached:
        common.print_table(
            f"Meta-training time until the seed-mean post-update return reaches {target:g}",
            ["run", "iteration", "seconds"],
            [
                [r["run"], r["iteration"] if r["iteration"] is not None else "never", r["seconds"] or "-"]
                for r in reached
            ],
        )
    record = {"rows": rows, "time_to_return": {"target": target, "runs": reached}, "complete": True}
    common.write_record(out, "outer_update", record, quick)
    return record


@common.entry_point
def main() -> None:
    p = common.parser(__doc__.split("\n")[0])
    p.add_argument(
        "--runs", nargs="*", type=Path, default=[], help="finished runs to read the time to a return from"
    )
    p.add_argument("--target", type=float, default=200.0, help="the seed-mean post-update return to reach")
    args = p.parse_args()
    run(args.quick, args.out, tuple(args.runs), args.target)


if __name__ == "__main__":
    main()
