"""Where the native backend's time goes on a CPU: bare ``mujoco.rollout`` variants against the env step.

Same work for every variant (``--tasks`` environments x 25 env steps x 4 physics steps, the
native backend's own models, states and controls; ``--distinct D``: D tasks, each over
``tasks / D`` consecutive environments, as the pipeline's ``tasks x rollouts`` batch, e.g. 40 x 25
at 1000), timed in interleaved rounds, best of ``--repeats``, as wall time and as CPU time of this
process (all threads; less sensitive to other processes on a shared host). The bare variants use
the call builders of ``walker_native.py`` with mujoco's input checks skipped and the outputs
preallocated, as the backend itself calls ``mujoco.rollout``, unless named otherwise:

* ``bare_whole``: one call over the whole horizon, the bound (every ratio is against it);
* ``bare_whole_checked``: the same with checks on and outputs allocated by the call (the bound
  ``walker_native.py`` reports);
* ``bare_whole_chunk_half``, ``bare_whole_one_model``: other thread-pool chunk size (n/2; the
  default is mujoco's), one model shared by all environments;
* ``bare_per_step``: one call per env step (``nstep=frame_skip``), as an env API must, and
  ``bare_per_step_chunk5``, ``bare_per_step_chunk_half``, ``bare_per_step_one_model`` (the last
  isolates re-touching every task's model each env step);
* ``step_batch_python``: the backend's host function ``NativeWalker.step_batch`` called from
  Python, no JAX;
* ``native_env``: the jitted ``WalkerEnv(backend="mujoco")`` env through the callback.

    python benchmarks/walker_native_gap.py --tasks 1000 --repeats 5
    python benchmarks/walker_native_gap.py --tasks 1000 --repeats 5 --distinct 40 \\
        --out benchmarks/results/walker_native_gap_cpu_distinct40.json
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

import numpy as np
from mujoco import rollout as mj_rollout

from benchmarks import common
from benchmarks.walker_native import (
    add_distinct,
    bare_call,
    bare_inputs,
    env_call,
    interleaved,
    native_host,
    record_head,
    workload,
)
from mwcnp_jax.envs.walker import WalkerEnv
from mwcnp_jax.envs.walker.native import PARAM_FIELDS
from mwcnp_jax.io import atomic_write_json

STEPS = 25


def variants(pool, n: int, distinct: int | None) -> tuple[dict, int]:
    """Builders of every variant's call, by name (built only when selected), and the number of models."""
    bare = bare_inputs(n, STEPS, distinct)
    fast: dict[str, Any] = {"skip_checks": True, "preallocate": True}
    per_step: dict[str, Any] = {"nstep": WalkerEnv.frame_skip, **fast}
    one_model = [bare.models[0]] * n

    def step_batch_python():
        host = native_host()
        params, state, actions = workload(n, STEPS, distinct)
        p = [np.asarray(getattr(params, f), np.float32) for f in PARAM_FIELDS]
        qpos0, qvel0 = np.asarray(state.qpos), np.asarray(state.qvel)
        wa0, acts = np.asarray(state.qacc_warmstart), np.asarray(actions)

        def call():
            qpos, qvel, wa = qpos0, qvel0, wa0
            for t in range(STEPS):
                qpos, qvel, wa = host.step_batch(qpos, qvel, wa, acts[:, t], *p)
            return qpos

        return call

    return {
        "bare_whole": lambda: bare_call(pool, bare, **fast),
        "bare_whole_checked": lambda: bare_call(pool, bare),
        "bare_whole_chunk_half": lambda: bare_call(pool, bare, chunk_size=n // 2, **fast),
        "bare_whole_one_model": lambda: bare_call(pool, bare, models=one_model, **fast),
        "bare_per_step": lambda: bare_call(pool, bare, **per_step),
        "bare_per_step_chunk5": lambda: bare_call(pool, bare, chunk_size=5, **per_step),
        "bare_per_step_chunk_half": lambda: bare_call(pool, bare, chunk_size=n // 2, **per_step),
        "bare_per_step_one_model": lambda: bare_call(pool, bare, models=one_model, **per_step),
        "step_batch_python": step_batch_python,
        "native_env": lambda: env_call("mujoco", n, STEPS, distinct),
    }, len({id(m) for m in bare.models})


@common.entry_point
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", type=int, default=1000, help="environments (default 1000)")
    parser.add_argument("--repeats", type=int, default=5)
    add_distinct(parser)
    parser.add_argument(
        "--variants", help="comma-separated variants to time (bare_whole always; default all)"
    )
    parser.add_argument(
        "--out", help="JSON path (default benchmarks/results/walker_native_gap_<backend>.json)"
    )
    args = parser.parse_args(argv)
    out = args.out or common.record_path(common.DEFAULT_OUT, "walker_native_gap", False)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)

    n = args.tasks
    pool = mj_rollout.Rollout(nthread=os.cpu_count())
    builders, n_models = variants(pool, n, args.distinct)
    only = set(args.variants.split(",")) if args.variants else set(builders)
    unknown = only - set(builders)
    if unknown:
        parser.error(f"unknown variants {sorted(unknown)}; known: {', '.join(builders)}")
    calls = {name: build() for name, build in builders.items() if name in only or name == "bare_whole"}
    record = {
        **record_head("walker_native_gap"),
        "tasks": n,
        "distinct_tasks": args.distinct or n,
        "models": n_models,
        "env_steps_per_call": STEPS,
        "repeats": args.repeats,
        "nthread": pool.nthread,
    }
    print(json.dumps({k: record[k] for k in ("hardware", "versions")}), flush=True)
    first, times, cpu = interleaved(calls, args.repeats)
    pool.close()
    best = {name: min(v) for name, v in times.items()}
    best_cpu = {name: min(v) for name, v in cpu.items()}
    work = n * STEPS * WalkerEnv.frame_skip
    record.update(
        {
            "load_average_at_end": os.getloadavg(),
            "first_call_s": first,
            "seconds_all": times,
            "cpu_seconds_all": cpu,
            "K_physics_steps_per_s": {name: work / b / 1e3 for name, b in best.items()},
            "K_physics_steps_per_cpu_s": {name: work / b / 1e3 for name, b in best_cpu.items()},
            "wall_ratio_to_bare_whole": {name: best["bare_whole"] / b for name, b in best.items()},
            "cpu_ratio_to_bare_whole": {name: best_cpu["bare_whole"] / b for name, b in best_cpu.items()},
        }
    )
    atomic_write_json(out, record)
    print(f"{n} environments, {args.distinct or n} tasks ({n_models} models), best of {args.repeats}")
    print(f"{'variant':<26} {'K phys/s':>9} {'K phys/cpu-s':>13} {'wall ratio':>11} {'cpu ratio':>10}")
    for name in calls:
        print(
            f"{name:<26} {record['K_physics_steps_per_s'][name]:>9.1f} "
            f"{record['K_physics_steps_per_cpu_s'][name]:>13.1f} "
            f"{record['wall_ratio_to_bare_whole'][name]:>11.3f} {record['cpu_ratio_to_bare_whole'][name]:>10.3f}"
        )
    print("load average start", record["load_average_at_start"], "end", record["load_average_at_end"])
    print("wrote", out)


if __name__ == "__main__":
    main()
