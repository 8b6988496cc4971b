"""Walker physics on a CPU: the MJX backend, the native backend through the env API, bare MuJoCo.

Four engines on the same work, in the same run, at each task count: every environment with its
task's random parameters (``--distinct D``: D tasks, each ``tasks / D`` consecutive environments,
task-major as the pipeline's ``tasks x rollouts`` batch; default every environment its own task),
the same initial states (``env.reset``) and the same random controls (``[tasks, steps, 6]``, each
held for ``frame_skip`` physics steps):

* ``mjx``: ``WalkerEnv(backend="mjx")`` (fast solver settings, the env defaults), a jitted
  ``vmap`` over tasks of a ``lax.scan`` over ``env.step``;
* ``native_env``: the same jitted function with ``WalkerEnv(backend="mujoco")``: every env step
  is one host callback stepping all tasks with ``mujoco.rollout`` (``nstep=frame_skip``) on
  ``os.cpu_count()`` threads, plus the env's JAX code (guard, observation, reward, done);
* ``bare_rollout``: one ``mujoco.rollout.rollout`` call over the whole horizon
  (``nstep = steps * frame_skip``) with the same models, states, controls and thread count, and
  no JAX at all: the bound the native backend is measured against;
* ``bare_rollout_per_step`` (extra): bare ``mujoco.rollout`` called once per env step
  (``nstep=frame_skip``) from Python, the same chunking as the backend without JAX, which
  separates the cost of stepping in ``frame_skip`` chunks from the cost of the callback.

The bare calls are built by :func:`bare_call` (also used by ``walker_native_gap.py``); here with
mujoco's input checks on and outputs allocated by each call.

Reported: physics steps/s = tasks * steps * frame_skip / wall seconds, and per CPU-second of this
process (all its threads; less sensitive to other processes on a shared host), best of ``--repeats`` timed
calls after a warm-up call (which compiles, and builds the native models); the engines are
timed in interleaved rounds, so load from other processes on a shared host hits them alike. Same solver settings
for all (Newton 2 iterations, 4 line-search steps, eulerdamp off).

    python benchmarks/walker_native.py            # 100 and 1000 tasks, 25 env steps
    python benchmarks/walker_native.py --tasks 1000 --distinct 40   # the pipeline's shape
    python benchmarks/walker_native.py --quick    # small smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from benchmarks import common
from benchmarks.walker_throughput import MUJOCO_PACKAGES
from mwcnp_jax.envs.walker import WalkerEnv
from mwcnp_jax.envs.walker import native as walker_native
from mwcnp_jax.envs.walker.native import NativeEngine, NativeWalker
from mwcnp_jax.io import atomic_write_json

TASK_COUNTS = (100, 1000)
QUICK_TASK_COUNTS = (16, 100)


def make_run(env: WalkerEnv):
    """jit(vmap over tasks) of a scan of ``env.step`` over given actions ``[steps, 6]``."""

    def one_task(state, params, actions):
        def body(carry, action):
            state, total = carry
            result = env.step(None, state, action, params)
            return (result.state, total + result.reward), result.done

        (state, total), done = jax.lax.scan(body, (state, 0.0), actions)
        return total, done.any(), state.qpos

    return jax.jit(jax.vmap(one_task))


def workload(n_tasks: int, steps: int, distinct: int | None = None):
    """Task parameters, initial states and controls ``[n_tasks, steps, 6]`` of ``n_tasks`` environments.

    ``distinct``: only that many tasks, each repeated over ``n_tasks // distinct`` consecutive
    environments (task-major, as the pipeline's ``tasks x rollouts`` batch); states and controls
    stay distinct. Default: every environment its own task.
    """
    env = WalkerEnv(backend="mjx")
    params = jax.jit(env.task_params)(jnp.arange(n_tasks))
    if distinct:
        if n_tasks % distinct:
            raise ValueError(f"{n_tasks} environments do not split into {distinct} equal tasks")
        idx = jnp.arange(n_tasks) // (n_tasks // distinct)
        params = jax.tree_util.tree_map(lambda x: x[idx], params)
    state, _ = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n_tasks), params)
    rng = np.random.default_rng(0)
    actions = jnp.asarray(rng.uniform(-1.0, 1.0, (n_tasks, steps, 6)), jnp.float32)
    return params, state, actions


def row(
    engine: str,
    n_tasks: int,
    steps: int,
    frame_skip: int,
    first: float,
    times: list,
    cpu_times: list,
    **extra,
) -> dict:
    best = min(times)
    work = n_tasks * steps * frame_skip
    return {
        "engine": engine,
        "tasks": n_tasks,
        "env_steps_per_call": steps,
        "frame_skip": frame_skip,
        "seconds_best": best,
        "seconds_all": times,
        "first_call_s": first,
        "physics_steps_per_s": work / best,
        "cpu_seconds_all": cpu_times,
        "physics_steps_per_cpu_s": work / min(cpu_times),
        **extra,
    }


def native_host() -> NativeWalker:
    """The host engine of a ``WalkerEnv(backend="mujoco")``."""
    return cast(NativeEngine, WalkerEnv(backend="mujoco").engine).host


def env_call(backend: common.WalkerBackend, n_tasks: int, steps: int, distinct: int | None = None):
    """The jitted env (``make_run``) of ``backend`` on the workload, blocked on."""
    env = WalkerEnv(backend=backend)
    params, state, actions = workload(n_tasks, steps, distinct)
    run = make_run(env)
    return lambda: jax.block_until_ready(run(state, params, actions))


class BareInputs(NamedTuple):
    """The workload as ``mujoco.rollout`` arrays, with the native backend's own models."""

    models: list  # one MjModel per environment (rows of one task share one)
    datas: list  # one MjData per thread
    initial: np.ndarray  # [n, 1 + nq + nv]: time, qpos, qvel
    control: np.ndarray  # [n, steps * frame_skip, nu]
    frame_skip: int
    timestep: float


def bare_inputs(n_tasks: int, steps: int, distinct: int | None = None) -> BareInputs:
    """The native backend's own models for the tasks, and the workload as rollout arrays."""
    env = WalkerEnv(backend="mujoco")
    engine = cast(NativeEngine, env.engine).host
    params, state, actions = workload(n_tasks, steps, distinct)
    flat = np.concatenate(
        [np.asarray(getattr(params, f), np.float32).reshape(n_tasks, -1) for f in walker_native.PARAM_FIELDS],
        1,
    )
    models = list(engine.models_for(flat))
    datas = [mujoco.MjData(models[0]) for _ in range(os.cpu_count() or 1)]
    initial = np.concatenate(
        [np.zeros((n_tasks, 1)), np.asarray(state.qpos, np.float64), np.asarray(state.qvel, np.float64)], 1
    )
    control = np.repeat(np.asarray(actions, np.float64), env.frame_skip, axis=1)
    return BareInputs(models, datas, initial, control, env.frame_skip, env.timestep)


def _outputs(n: int, nstep: int, nstate: int) -> dict:
    return {"state": np.empty((n, nstep, nstate)), "sensordata": np.empty((n, nstep, 0))}


def bare_call(
    pool,
    bare: BareInputs,
    nstep: int | None = None,
    models: list | None = None,
    chunk_size: int | None = None,
    skip_checks: bool = False,
    preallocate: bool = False,
) -> Callable[[], np.ndarray]:
    """Bare ``mujoco.rollout`` over the horizon in calls of ``nstep`` physics steps -> final states.

    ``nstep``: default the whole horizon in one call (the bound); ``frame_skip``: one call per env
    step, as an env API must, the warm start carried between calls as the backend does (the last
    two physics steps' velocity difference). ``models``: instead of ``bare.models`` (e.g. one
    model for all); ``chunk_size``: the thread pool's (default mujoco's); ``skip_checks``:
    mujoco's; ``preallocate``: output arrays allocated once here, not by every call.
    """
    models = bare.models if models is None else models
    n, horizon = bare.control.shape[:2]
    k = horizon if nstep is None else nstep
    calls, qvel = horizon // k, 1 + models[0].nq
    out = _outputs(n, k, bare.initial.shape[1]) if preallocate else {}

    def call():
        current, warm = bare.initial, np.zeros((n, models[0].nv))
        for t in range(calls):
            state = pool.rollout(
                models,
                bare.datas,
                current,
                np.ascontiguousarray(bare.control[:, t * k : (t + 1) * k]),
                initial_warmstart=warm,
                nstep=k,
                skip_checks=skip_checks,
                chunk_size=chunk_size,
                **out,
            )[0]
            if t + 1 < calls:
                warm = (state[:, -1, qvel:] - state[:, -2, qvel:]) / bare.timestep
            current = np.ascontiguousarray(state[:, -1])
        return current

    return call


def interleaved(calls: dict, repeats: int, after: Callable | None = None):
    """A warm-up call of each, then ``repeats`` rounds of one call each (the host may be shared).

    -> ``(first_call_s, wall_s, cpu_s)``, dicts by name; ``after(name, output, wall_s)`` sees every
    timed call. CPU time is this process's (all its threads).
    """
    first: dict[str, float] = {}
    times: dict[str, list[float]] = {name: [] for name in calls}
    cpu: dict[str, list[float]] = {name: [] for name in calls}
    for name, call in calls.items():
        start = time.perf_counter()
        call()
        first[name] = time.perf_counter() - start
    for _ in range(repeats):
        for name, call in calls.items():
            start, cpu_start = time.perf_counter(), time.process_time()
            out = call()
            times[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - cpu_start)
            if after is not None:
                after(name, out, times[name][-1])
    return first, times, cpu


def measure(n_tasks: int, steps: int, repeats: int, pool, distinct: int | None = None) -> list[dict]:
    """All engines at one task count, timed in interleaved rounds (the host may be shared)."""
    bare = bare_inputs(n_tasks, steps, distinct)
    engine = native_host()
    native, host_seconds = env_call("mujoco", n_tasks, steps, distinct), [0.0]

    def native_env():  # the host callback's time inside the call
        before = engine.host_seconds
        out = native()
        host_seconds[0] = engine.host_seconds - before
        return out

    calls = {
        "mjx": env_call("mjx", n_tasks, steps, distinct),
        "native_env": native_env,
        "bare_rollout": bare_call(pool, bare),
        "bare_rollout_per_step": bare_call(pool, bare, nstep=WalkerEnv.frame_skip),
    }
    host, finite = [], {}

    def after(name, out, seconds):
        if name == "native_env":
            host.append(host_seconds[0] / seconds)
        if name in ("mjx", "native_env"):
            total, _, qpos = out
            finite[name] = bool(np.isfinite(np.asarray(total)).all() & np.isfinite(np.asarray(qpos)).all())

    first, times, cpu_times = interleaved(calls, repeats, after)
    rows = []
    for name in calls:
        extra: dict = {"distinct_tasks": distinct or n_tasks, "models": len({id(m) for m in bare.models})}
        if name.startswith("bare"):
            extra["nthread"] = pool.nthread
        if name == "native_env":
            extra["host_callback_time_fraction"] = host
        if name in finite:
            extra["all_finite"] = finite[name]
        rows.append(
            row(
                name, n_tasks, steps, WalkerEnv.frame_skip, first[name], times[name], cpu_times[name], **extra
            )
        )
    return rows


def record_head(benchmark: str, quick: bool = False) -> dict:
    """The record's provenance: command, hardware, versions, the env's solver settings."""
    return {
        "benchmark": benchmark,
        "quick": quick,
        "command": common.command(),
        "hardware": common.hardware(),
        "versions": common.versions(MUJOCO_PACKAGES),
        "load_average_at_start": os.getloadavg(),
        "settings": {
            k: getattr(WalkerEnv, k)
            for k in ("timestep", "frame_skip", "iterations", "ls_iterations", "eulerdamp")
        },
    }


def add_distinct(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--distinct",
        type=int,
        help="distinct tasks, each over tasks/D consecutive environments (default: all distinct)",
    )


@common.entry_point
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    parser.add_argument("--tasks", type=int, nargs="*", help=f"task counts (default {TASK_COUNTS})")
    parser.add_argument("--steps", type=int, help="env steps per timed call (default 25; quick 10)")
    parser.add_argument("--repeats", type=int, default=3)
    add_distinct(parser)
    parser.add_argument(
        "--out", help="JSON path (default benchmarks/results/walker_native[_quick]_<backend>.json)"
    )
    args = parser.parse_args(argv)

    counts = args.tasks or (QUICK_TASK_COUNTS if args.quick else TASK_COUNTS)
    steps = args.steps or (10 if args.quick else 25)
    repeats = 1 if args.quick else args.repeats
    out = args.out or common.record_path(common.DEFAULT_OUT, "walker_native", args.quick)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    record = {**record_head("walker_native", args.quick), "distinct_tasks": args.distinct, "rows": []}
    print(json.dumps({k: record[k] for k in ("hardware", "versions")}))
    print(f"{'engine':<22} {'tasks':>6} {'K phys/s':>10} {'K phys/cpu-s':>13} {'best s':>8} {'first s':>8}")

    def add(r):
        record["rows"].append(r)
        print(
            f"{r['engine']:<22} {r['tasks']:>6} {r['physics_steps_per_s'] / 1e3:>10.1f} "
            f"{r['physics_steps_per_cpu_s'] / 1e3:>13.1f} "
            f"{r['seconds_best']:>8.3f} {r['first_call_s']:>8.2f}",
            flush=True,
        )
        atomic_write_json(out, record)

    ratios = {}
    pool = mj_rollout.Rollout(nthread=os.cpu_count())
    for n in counts:
        rows = {}
        for r in measure(n, steps, repeats, pool, args.distinct):
            rows[r["engine"]] = r["physics_steps_per_s"]
            rows[r["engine"] + "_cpu"] = r["physics_steps_per_cpu_s"]
            add(r)
        ratios[n] = {
            f"native_env_over_{other}{suffix}": rows["native_env" + suffix] / rows[other + suffix]
            for suffix in ("", "_cpu")
            for other in ("mjx", "bare_rollout", "bare_rollout_per_step")
        }
    record["ratios"] = ratios
    record["load_average_at_end"] = os.getloadavg()
    atomic_write_json(out, record)
    pool.close()
    for n, r in ratios.items():
        print(f"{n} tasks: " + ", ".join(f"{k} {v:.2f}" for k, v in r.items()))
    print("wrote", out)


if __name__ == "__main__":
    main()
