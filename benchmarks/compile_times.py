"""Compile time of each jitted entry point on the point env: ``jax.jit(f).lower(...).compile()``.

Entry points as the point experiment (``experiments/point.py``, preset ``paper``) jits them:
``MetaTrainer.run`` over a chunk of 100 iterations (reference config, 10 tasks x 25 rollouts),
``MetaTrainer.step``, ``CNPTrainer.run`` over a chunk of 500 steps (64 task batches, up to 10
context + 32 targets, on a synthetic point dataset), ``CNPTrainer.step``, and ``Evaluator.evaluate_tasks``
over the 10 target tasks with the default ``EvalConfig`` (25 adaptation rollouts, 25 evaluation
rollouts, 5 seeds). Lowering (tracing to StableHLO) and XLA compilation are timed separately,
under the two PRNG implementations (``threefry2x32``, JAX's default, and ``rbg``, the
experiments' default; ``--quick``: ``rbg`` only, the steps and the evaluation, no chunked runs); ``jax.clear_caches()`` runs before each measurement so nothing is reused.

    python -m benchmarks.compile_times [--quick] [--out DIR]
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp

import mwcnp_jax as mw
from benchmarks import common
from benchmarks.cnp_throughput import synthetic
from mwcnp_jax.adapt import EvalConfig, Evaluator
from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer
from mwcnp_jax.norml import REFERENCE_CONFIGS, MetaTrainer


def entry_points(quick: bool):
    """``name -> (jitted fn, args)`` built under the current PRNG implementation."""
    env = mw.make("point")
    norml_cfg = REFERENCE_CONFIGS["point_norml"]
    cnp_cfg = CNPConfig(max_context=10, n_targets=32, batch_tasks=64, n_steps=3000, steps_per_chunk=500)
    eval_cfg = EvalConfig(n_seeds=2, n_eval_rollouts=10) if quick else EvalConfig()
    meta_chunk, cnp_chunk = (10, 50) if quick else (100, 500)
    trainer = MetaTrainer(env, norml_cfg)
    meta_state = trainer.init(jax.random.PRNGKey(0))
    cnp = CNP(env.obs_dim, env.act_dim, cnp_cfg)
    cnp_trainer = CNPTrainer(cnp)
    normalizer, data = synthetic(env.obs_dim, env.act_dim, n_batches=256, per_batch=500)
    cnp_state = cnp_trainer.init(jax.random.PRNGKey(1), normalizer)
    targets = env.task_params(jnp.asarray(env.target_task_ids))
    key = jax.random.PRNGKey(2)
    evaluate = Evaluator(env, norml_cfg, cnp, eval_cfg).evaluate_tasks
    return {
        f"MetaTrainer.run ({meta_chunk} iterations)": (
            jax.jit(trainer.run, static_argnums=2),
            (meta_state, key, meta_chunk),
        ),
        "MetaTrainer.step": (jax.jit(trainer.step), (meta_state, key)),
        f"CNPTrainer.run ({cnp_chunk} steps)": (
            jax.jit(cnp_trainer.run, static_argnums=3),
            (cnp_state, key, data, cnp_chunk),
        ),
        "CNPTrainer.step": (jax.jit(cnp_trainer.step), (cnp_state, key, data)),
        f"evaluate_tasks (10 targets x {eval_cfg.n_seeds} seeds)": (
            jax.jit(evaluate),
            (meta_state.params, cnp_state.model, targets, key),
        ),
    }


def measure(name: str, quick: bool, repeats: int) -> dict:
    lower_s, compile_s = [], []
    for _ in range(repeats):
        jax.clear_caches()
        fn, args = entry_points(quick)[name]
        start = time.perf_counter()
        lowered = fn.lower(*args)
        mid = time.perf_counter()
        lowered.compile()
        end = time.perf_counter()
        lower_s.append(mid - start)
        compile_s.append(end - mid)
    return {
        "entry_point": name,
        "lower_s": lower_s,
        "compile_s": compile_s,
        "lower_median_s": statistics.median(lower_s),
        "compile_median_s": statistics.median(compile_s),
        "total_median_s": statistics.median([a + b for a, b in zip(lower_s, compile_s, strict=True)]),
    }


def run(quick: bool = False, out=common.DEFAULT_OUT, repeats: int | None = None) -> dict:
    repeats = repeats or (1 if quick else 2)
    original = jax.config.values["jax_default_prng_impl"]
    cache_on = jax.config.values["jax_enable_compilation_cache"]
    jax.config.update("jax_enable_compilation_cache", False)  # a persistent cache would serve the compiles
    results, rows = [], []
    try:
        for impl in ("rbg",) if quick else ("threefry2x32", "rbg"):
            jax.config.update("jax_default_prng_impl", impl)
            # a smoke run leaves out the chunked runs, which scan the steps measured beside them
            names = [n for n in entry_points(quick) if not (quick and ".run (" in n)]
            for name in names:
                r = measure(name, quick, repeats)
                r["prng_impl"] = impl
                results.append(r)
                rows.append(
                    [
                        name,
                        impl,
                        f"{r['lower_median_s']:.2f} s",
                        f"{r['compile_median_s']:.2f} s",
                        f"{r['total_median_s']:.2f} s",
                    ]
                )
                print(f"[compile_times] {name} ({impl}): {r['total_median_s']:.2f} s", flush=True)
    finally:
        jax.config.update("jax_default_prng_impl", original)
        jax.config.update("jax_enable_compilation_cache", cache_on)
    record = {"repeats": repeats, "results": results}
    record["table"] = common.print_table(
        f"compile times, point env ({common.hardware()['label']}), median of {repeats}",
        ["entry point", "PRNG", "lower", "compile", "total"],
        rows,
    )
    common.write_record(out, "compile_times", record, quick)
    return record


@common.entry_point
def main() -> None:
    p = common.parser(__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=None, help="measurements per entry point")
    args = p.parse_args()
    run(args.quick, args.out, args.repeats)


if __name__ == "__main__":
    main()
