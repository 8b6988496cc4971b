"""Throughput of the full Walker2DRandParams env step (MJX, and MJX's Warp implementation)
against the number of tasks.

Each measurement is one jitted ``vmap`` over tasks of a ``lax.scan`` over ``--steps`` env steps
(``WalkerEnv.step``: per-task model build, ``frame_skip`` physics steps, divergence guard,
observation, reward, done), every task with its own random parameters and random actions.
Reported: env steps/s = tasks * steps / time and physics steps/s = env steps/s * frame_skip,
best of ``--repeats`` timed calls after a warm-up (compile) call.

Solver settings are compared in the same run: the env's defaults ("fast": Newton 2 iterations,
4 line-search steps, eulerdamp off) against brax's MJX defaults ("brax_default": 4 / 50,
eulerdamp on) at every task count, and a few other settings at the largest count only. Native
MuJoCo C (``mujoco.rollout`` with ``os.cpu_count()`` threads, one MjModel per task with the same
kind of parameters) is measured on the host CPU as a reference. ``--backends mjx warp`` also times
the same env on MJX's Warp implementation (``WalkerEnv(backend="warp")``, warp-lang installed) at
every task count and main setting, in the same run.

    python benchmarks/walker_throughput.py            # full sweep for this platform
    python benchmarks/walker_throughput.py --quick    # small smoke run
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import time
from typing import Any, Literal, TypedDict

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from benchmarks import common
from mwcnp_jax.envs.walker import WalkerEnv, load_mj_model
from mwcnp_jax.io import atomic_write_json


class Solver(TypedDict):
    """MJX solver settings: ``WalkerEnv`` fields."""

    iterations: int
    ls_iterations: int
    eulerdamp: bool


SETTINGS: dict[str, Solver] = {
    "fast": dict(iterations=2, ls_iterations=4, eulerdamp=False),
    "brax_default": dict(iterations=4, ls_iterations=50, eulerdamp=True),
    "it4_ls4_eulerdamp": dict(iterations=4, ls_iterations=4, eulerdamp=True),
    "it4_ls4": dict(iterations=4, ls_iterations=4, eulerdamp=False),
    "it3_ls4": dict(iterations=3, ls_iterations=4, eulerdamp=False),
    "it2_ls4_eulerdamp": dict(iterations=2, ls_iterations=4, eulerdamp=True),
}
MAIN_SETTINGS = ("fast", "brax_default")
TASK_COUNTS = {"gpu": (1, 64, 1024, 4096, 16384), "cpu": (1, 16, 64, 256)}
QUICK_TASK_COUNTS = {"gpu": (1, 1024), "cpu": (1, 64)}


MUJOCO_PACKAGES = ("mujoco", "mujoco-mjx")


def make_rollout(env: WalkerEnv, steps: int):
    """jit(vmap over tasks) of a ``steps``-long scan of env steps with uniform random actions."""

    def one_task(key, params):
        state, _ = env.reset(key, params)

        def body(carry, step_key):
            state, total = carry
            action = jax.random.uniform(step_key, (env.act_dim,), minval=-1.0, maxval=1.0)
            result = env.step(None, state, action, params)
            return (result.state, total + result.reward), None

        (state, total), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(key, steps))
        return total, state.qpos

    return jax.jit(jax.vmap(one_task))


def timed_row(
    engine: str, setting: str, n_tasks: int, steps: int, frame_skip: int, call, repeats: int
) -> tuple[dict, Any]:
    """Time ``call()`` (best of ``repeats`` after a first, compiling call) -> (the row fields both
    engines share, the first call's result)."""
    start = time.perf_counter()
    first = common.block(call())
    first_call_s = time.perf_counter() - start
    timing = common.time_call(call, repeats, warmup=0)
    env_steps = n_tasks * steps / timing["min_s"]
    row = {
        "engine": engine,
        "setting": setting,
        "tasks": n_tasks,
        "env_steps_per_call": steps,
        "frame_skip": frame_skip,
        "seconds_best": timing["min_s"],
        "seconds_all": timing["times_s"],
        "compile_and_first_call_s": first_call_s,
        "env_steps_per_s": env_steps,
        "physics_steps_per_s": env_steps * frame_skip,
    }
    return row, first


def time_mjx(
    setting: str, n_tasks: int, steps: int, repeats: int, backend: Literal["mjx", "warp"] = "mjx"
) -> dict:
    env = WalkerEnv(backend=backend, **SETTINGS[setting], warp_max_worlds=max(n_tasks, 1))
    params = jax.jit(env.task_params)(jnp.arange(n_tasks))
    keys = jax.random.split(jax.random.PRNGKey(0), n_tasks)
    run = make_rollout(env, steps)
    row, (total, qpos) = timed_row(
        backend, setting, n_tasks, steps, env.frame_skip, lambda: run(keys, params), repeats
    )
    finite = np.isfinite(np.asarray(total)).all() & np.isfinite(np.asarray(qpos)).all()
    return {**row, **SETTINGS[setting], "all_finite": bool(finite)}


def time_native(n_tasks: int, steps: int, repeats: int, setting: str) -> dict:
    env = (
        WalkerEnv(backend="mjx", **SETTINGS[setting])
        if setting != "native_default"
        else WalkerEnv(backend="mjx")
    )
    params = jax.tree_util.tree_map(np.asarray, env.task_params(jnp.arange(n_tasks)))
    if setting == "native_default":
        nominal = load_mj_model(env.timestep, iterations=100, ls_iterations=50, eulerdamp=True)
    else:
        nominal = load_mj_model(env.timestep, env.iterations, env.ls_iterations, env.eulerdamp)
    models = []
    for i in range(n_tasks):
        model = copy.copy(nominal)
        model.body_mass[:] *= params.body_mass[i]
        model.body_inertia[:] *= params.body_inertia[i]
        model.geom_friction[:] *= params.geom_friction[i]
        model.dof_damping[:] *= params.dof_damping[i]
        models.append(model)
    nthread = os.cpu_count() or 1
    datas = [mujoco.MjData(models[0]) for _ in range(nthread)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    initial = np.zeros((n_tasks, mujoco.mj_stateSize(models[0], spec)))
    for i in range(n_tasks):
        mujoco.mj_getState(models[i], mujoco.MjData(models[i]), initial[i], spec)
    nstep = steps * env.frame_skip
    rng = np.random.default_rng(0)
    control = np.repeat(rng.uniform(-1, 1, (n_tasks, steps, env.act_dim)), env.frame_skip, axis=1)
    row, _ = timed_row(
        "mujoco_c_rollout",
        setting,
        n_tasks,
        steps,
        env.frame_skip,
        lambda: mj_rollout.rollout(models, datas, initial, control, nstep=nstep),
        repeats,
    )
    return {**row, "nthread": nthread}


def print_row(row: dict) -> None:
    print(
        f"{row['engine']:<17} {row['setting']:<18} {row['tasks']:>6} "
        f"{row['env_steps_per_s'] / 1e3:>12.1f} {row['physics_steps_per_s'] / 1e6:>10.3f} "
        f"{row.get('compile_and_first_call_s', float('nan')):>9.1f}",
        flush=True,
    )


@common.entry_point
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    parser.add_argument("--tasks", type=int, nargs="*", help="task counts (default per platform)")
    parser.add_argument("--steps", type=int, help="env steps per timed call")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-extra", action="store_true", help="skip the extra solver settings")
    parser.add_argument(
        "--backends",
        nargs="*",
        default=["mjx"],
        choices=["mjx", "warp"],
        help="env backends timed at every task count (default: mjx)",
    )
    parser.add_argument("--native-tasks", type=int, help="tasks for native MuJoCo (default: min(max, 1024))")
    parser.add_argument(
        "--out", help="JSON path (default benchmarks/results/walker_throughput[_quick]_<backend>.json)"
    )
    args = parser.parse_args(argv)

    backend = "gpu" if jax.default_backend() == "gpu" else "cpu"
    counts = args.tasks or (QUICK_TASK_COUNTS if args.quick else TASK_COUNTS)[backend]
    steps = args.steps or (10 if args.quick else (100 if backend == "gpu" else 25))
    repeats = 1 if args.quick else args.repeats
    out = args.out or common.record_path(common.DEFAULT_OUT, "walker_throughput", args.quick)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    record = {
        "benchmark": "walker_throughput",
        "quick": args.quick,
        "command": common.command(),
        "hardware": common.hardware(),
        "versions": common.versions(MUJOCO_PACKAGES),
        "env": {"timestep": WalkerEnv.timestep, "frame_skip": WalkerEnv.frame_skip},
        "settings": SETTINGS,
        "rows": [],
    }
    print(json.dumps({k: record[k] for k in ("hardware", "versions")}))
    print(f"{'engine':<17} {'setting':<18} {'tasks':>6} {'K env st/s':>12} {'M phys/s':>10} {'compile s':>9}")

    def add(row):
        record["rows"].append(row)
        print_row(row)
        atomic_write_json(out, record)  # after every row, so a cut-off run keeps its results

    for n_tasks in counts:
        for setting in MAIN_SETTINGS:
            for env_backend in args.backends:
                add(time_mjx(setting, n_tasks, steps, repeats, env_backend))
    if not (args.quick or args.no_extra):
        for setting in SETTINGS:
            if setting not in MAIN_SETTINGS:
                add(time_mjx(setting, max(counts), steps, repeats))
    native_tasks = args.native_tasks or min(max(counts), 1024)
    for setting in ("native_default", "fast"):
        add(time_native(native_tasks, steps, repeats, setting))

    fast = {r["tasks"]: r for r in record["rows"] if r["setting"] == "fast" and r["engine"] == "mjx"}
    brax = {r["tasks"]: r for r in record["rows"] if r["setting"] == "brax_default" and r["engine"] == "mjx"}
    record["speedup_fast_over_brax_default"] = {
        n: fast[n]["physics_steps_per_s"] / brax[n]["physics_steps_per_s"] for n in fast if n in brax
    }
    if "warp" in args.backends:
        warp = {r["tasks"]: r for r in record["rows"] if r["setting"] == "fast" and r["engine"] == "warp"}
        record["speedup_warp_fast_over_mjx_fast"] = {
            n: warp[n]["physics_steps_per_s"] / fast[n]["physics_steps_per_s"] for n in warp if n in fast
        }
        print(
            "speedup warp fast / mjx fast:",
            {n: round(v, 2) for n, v in record["speedup_warp_fast_over_mjx_fast"].items()},
        )
    atomic_write_json(out, record)
    print(
        "speedup fast / brax_default:",
        {n: round(v, 2) for n, v in record["speedup_fast_over_brax_default"].items()},
    )
    print("wrote", out)


if __name__ == "__main__":
    main()
