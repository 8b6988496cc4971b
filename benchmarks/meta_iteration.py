"""One NoRML meta-train iteration: the jitted ``MetaTrainer.step`` against a sequential reference.

The sequential reference samples the way NoRML's original code does (``norml/rollout_service.py``
of google-research): tasks one after another; within a task, the task's 25 parallel rollouts step
together, one policy call per time step on the batch of their observations (there a
``session.run``, here a numpy MLP forward of the same 2 x 50 tanh policy), then a Python loop over
the 25 environments, each stepped on its own (here a numpy object implementing the point
equations ``p' = clip(p + R(phi) clip(a, -1, 1), -2, 2)``, ``r = -||p' - goal||``), with per-step
Python list appends as there. The learning work is done the way a TF graph is called once per
batch: one call per task of a jitted JAX inner update (``inner_update``: the adapted policy comes
back to the host for the outer-phase sampling), and one call per iteration of a jitted JAX outer
step (second-order ``value_and_grad`` of ``outer_loss`` + Adam, exactly MetaTrainer's update).
Counts match the JAX iteration: tasks x 25 rollouts x 2 phases x horizon 10. The reference leaves
out the inter-process messaging of the original (its environments run in worker processes), so
it is faster than the original and the ratio is conservative.

    python -m benchmarks.meta_iteration [--quick] [--out DIR]
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np
import optax

import mwcnp_jax as mw
from benchmarks import common
from mwcnp_jax.envs import cartpole as cp
from mwcnp_jax.envs.point import GOAL, OBS_SCALE, POSITION_BOUND
from mwcnp_jax.norml import (
    PHASES_PER_BATCH,
    REFERENCE_CONFIGS,
    MetaTrainer,
    MetaTrainState,
    inner_update,
    make_optimizer,
    outer_loss,
)
from mwcnp_jax.rollout import Transition

# ---------------------------------------------------------------- the sequential reference


class NumpyPointEnv:
    """The point environment as a gym-style Python object (one instance per rollout)."""

    def __init__(self, phi: float):
        self.rotation = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]], np.float32)
        self.goal = np.asarray(GOAL, np.float32)
        self.position = np.zeros(2, np.float32)

    def reset(self) -> np.ndarray:
        self.position = np.zeros(2, np.float32)
        return self.position * OBS_SCALE

    def step(self, action: np.ndarray):
        moved = self.position + self.rotation @ np.clip(action, -1.0, 1.0)
        self.position = np.clip(moved, -POSITION_BOUND, POSITION_BOUND)
        reward = -float(np.linalg.norm(self.position - self.goal))
        return self.position * OBS_SCALE, reward, False, {}


class NumpyCartpoleEnv:
    """The cart-pole with a biased angle sensor as a gym-style Python object (classic equations)."""

    def __init__(self, bias: float, rng: np.random.Generator, terminate: bool = True):
        self.bias, self.rng, self.terminate = bias, rng, terminate
        self.physics = np.zeros(4)

    def _obs(self) -> np.ndarray:
        return (self.physics + np.array([0.0, 0.0, self.bias, 0.0])).astype(np.float32)

    def reset(self) -> np.ndarray:
        self.physics = self.rng.uniform(-0.05, 0.05, 4)
        return self._obs()

    def step(self, action: np.ndarray):
        x, x_dot, theta, theta_dot = self.physics
        force = cp.FORCE_MAG * float(np.clip(action[0], -1.0, 1.0))
        cos, sin = np.cos(theta), np.sin(theta)
        temp = (force + cp.POLE_MASS_LENGTH * theta_dot**2 * sin) / cp.TOTAL_MASS
        theta_acc = (cp.GRAVITY * sin - cos * temp) / (
            cp.HALF_LENGTH * (4.0 / 3.0 - cp.POLE_MASS * cos**2 / cp.TOTAL_MASS)
        )
        x_acc = temp - cp.POLE_MASS_LENGTH * theta_acc * cos / cp.TOTAL_MASS
        self.physics = np.array(
            [
                x + cp.TAU * x_dot,
                x_dot + cp.TAU * x_acc,
                theta + cp.TAU * theta_dot,
                theta_dot + cp.TAU * theta_acc,
            ]
        )
        done = abs(self.physics[0]) >= cp.X_LIMIT or abs(self.physics[2]) >= cp.THETA_LIMIT
        return self._obs(), 1.0, bool(done) and self.terminate, {}


def numpy_envs(env, terminate: bool = True):
    """``make(task_id, rng) -> numpy env`` for the point agent or the cart-pole.

    ``terminate=False`` runs cart-pole episodes to the horizon: the work of a trained policy.
    """
    params = env.task_params(env.train_task_ids)
    if env.name == "point":
        phis = np.asarray(params.phi)
        return lambda task, rng: NumpyPointEnv(float(phis[task]))
    biases = np.asarray(params.bias)
    return lambda task, rng: NumpyCartpoleEnv(float(biases[task]), rng, terminate)


def numpy_policy(policy_params):
    """The Gaussian policy as numpy: ``(obs [n, d], rng) -> actions [n, a]``."""
    host = jax.device_get(policy_params)["params"]
    layers = [host["MLP_0"][f"Dense_{i}"] for i in range(len(host["MLP_0"]))]
    std = np.exp(host["log_std"])

    def act(obs, rng):
        x = obs
        for i, layer in enumerate(layers):
            x = x @ layer["kernel"] + layer["bias"]
            if i < len(layers) - 1:
                x = np.tanh(x)
        return (x + std * rng.standard_normal(x.shape)).astype(np.float32)

    return act


def sample_task(envs: list[NumpyPointEnv], act, rng, horizon: int) -> Transition:
    """Rollouts of one task the way NoRML's RolloutServiceLocal.perform_rollouts does."""
    n = len(envs)
    state = np.stack([env.reset() for env in envs])
    states = [[state[i]] for i in range(n)]
    actions: list[list[np.ndarray]] = [[] for _ in range(n)]
    rewards: list[list[float]] = [[] for _ in range(n)]
    alive = np.ones(n, bool)
    mask = np.zeros((n, horizon), bool)
    dones = np.zeros((n, horizon), bool)
    for t in range(horizon):
        if not alive.any():
            break
        action = act(state, rng)  # one policy call per step on the task's batch
        new_state = state.copy()
        for i, env in enumerate(envs):  # each live environment stepped on its own
            if not alive[i]:
                continue
            obs, reward, done, _ = env.step(action[i])
            new_state[i] = obs
            mask[i, t], dones[i, t] = True, done
            alive[i] = not done
            states[i].append(obs)
            actions[i].append(action[i])
            rewards[i].append(reward)
        state = new_state
    act_dim = len(actions[0][0])
    pad = lambda rows, width, fill: np.asarray([r + [fill] * (width - len(r)) for r in rows], np.float32)
    obs = pad(states, horizon + 1, np.zeros_like(state[0]))  # [n, T + 1, d]
    time = np.broadcast_to(np.arange(horizon, dtype=np.int32), (n, horizon))
    # numpy arrays in the fields typed jax.Array: the jitted update takes either
    return Transition._make(
        (
            obs[:, :-1],
            pad(actions, horizon, np.zeros(act_dim, np.float32)),
            pad(rewards, horizon, 0.0),
            obs[:, 1:],
            dones,
            mask,
            time,
        )
    )


def make_reference(env, cfg, terminate: bool = True):
    """The sequential reference iteration; returns ``iterate(state, task_ids, rng) -> state``."""
    trainer = MetaTrainer(env, cfg)
    nets = trainer.nets

    @jax.jit
    def inner_fn(params, batch):  # one call per task, like a session.run of the inner step
        return inner_update(nets, cfg, params, batch, env.horizon)

    @jax.jit
    def outer_fn(state: MetaTrainState, inner_batch, outer_batch):  # one call per iteration
        loss, grads = jax.value_and_grad(
            lambda p: outer_loss(nets, cfg, p, inner_batch, outer_batch, env.horizon)
        )(state.params)
        updates, opt_state = make_optimizer(cfg).update(grads, state.opt_state, state.params)
        return MetaTrainState(
            optax.apply_updates(state.params, updates), opt_state, state.iteration + 1, state.skipped_updates
        ), loss

    make_env = numpy_envs(env, terminate)

    def iterate(state: MetaTrainState, task_ids: np.ndarray, rng) -> MetaTrainState:
        act = numpy_policy(state.params.policy)
        inner, outer = [], []
        for task in task_ids:
            envs = [make_env(task, rng) for _ in range(cfg.rollouts_per_task)]
            batch = sample_task(envs, act, rng, env.horizon)
            adapted = inner_fn(state.params, batch)
            outer.append(sample_task(envs, numpy_policy(adapted), rng, env.horizon))
            inner.append(batch)
        stack = lambda rows: jax.tree_util.tree_map(lambda *x: np.stack(x), *rows)
        state, loss = outer_fn(state, stack(inner), stack(outer))
        return jax.block_until_ready(state)

    return trainer, iterate


def time_reference(env, cfg, repeats: int, warmup: int = 2, terminate: bool = True) -> dict:
    trainer, iterate = make_reference(env, cfg, terminate)
    state = trainer.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    pool = np.arange(len(env.train_task_ids))
    holder = {"state": state}

    def once():
        holder["state"] = iterate(holder["state"], rng.choice(pool, cfg.tasks_per_iteration), rng)
        return holder["state"]

    return common.time_call(once, repeats, warmup=warmup)


# ---------------------------------------------------------------- the jitted iteration


_STEPS: dict = {}


def jitted_step(env, cfg):
    """``jax.jit(MetaTrainer(env, cfg).step)``, one per (env, cfg) so each compiles once."""
    if (env, cfg) not in _STEPS:
        _STEPS[(env, cfg)] = jax.jit(MetaTrainer(env, cfg).step)
    return _STEPS[(env, cfg)]


def jax_step_timer(env, cfg, host_log: bool):
    """A closure running one jitted iteration (optionally copying the log to the host)."""
    trainer = MetaTrainer(env, cfg)
    step = jitted_step(env, cfg)
    holder = {"state": trainer.init(jax.random.PRNGKey(0)), "i": 0}
    base = jax.random.PRNGKey(1)

    def once():
        holder["i"] += 1
        state, metrics, log = step(holder["state"], jax.random.fold_in(base, holder["i"]))
        holder["state"] = state
        if host_log:
            log = jax.device_get(log)
        return state, metrics, log

    return once


def compile_seconds(fn) -> float:
    start = time.perf_counter()
    common.block(fn())
    return time.perf_counter() - start


def steps_per_iteration(env, cfg) -> int:
    return cfg.tasks_per_iteration * cfg.rollouts_per_task * PHASES_PER_BATCH * env.horizon


def log_bytes(env, cfg) -> int:
    r = cfg.logged_rollouts_per_batch
    per_step = (2 * env.obs_dim + env.act_dim) * 4 + 1
    return cfg.tasks_per_iteration * r * env.horizon * per_step + 4 * cfg.tasks_per_iteration


def run(quick: bool = False, out=common.DEFAULT_OUT) -> dict:
    gpu = common.on_gpu()
    env = mw.make("point")
    base_cfg = REFERENCE_CONFIGS["point_norml"]
    repeats = 3 if quick else 10
    record: dict = {"config": dataclasses.asdict(base_cfg)}

    # 1. reference config: jitted step vs the sequential reference, in the same run
    once = jax_step_timer(env, base_cfg, host_log=False)
    compile_s = compile_seconds(once)
    jax_t = common.time_call(once, repeats=repeats * 3)
    ref_t = time_reference(env, base_cfg, repeats=1 if quick else 7, warmup=0 if quick else 2)
    n_steps = steps_per_iteration(env, base_cfg)
    ratio = ref_t["median_s"] / jax_t["median_s"]
    record["reference_config"] = {
        "env_steps_per_iteration": n_steps,
        "jax": jax_t,
        "jax_first_call_s": compile_s,
        "sequential_reference": ref_t,
        "speedup": ratio,
    }
    rows: list[list[Any]] = [
        [
            "MetaTrainer.step (jit)",
            common.fmt_s(jax_t["median_s"]),
            common.fmt_rate(n_steps / jax_t["median_s"]),
            f"{ratio:.1f}x",
        ],
        [
            "sequential reference",
            common.fmt_s(ref_t["median_s"]),
            common.fmt_rate(n_steps / ref_t["median_s"]),
            "1x",
        ],
    ]
    record["reference_config"]["table"] = common.print_table(
        f"meta-iteration, point, 10 tasks x 25 rollouts x 2 phases x 10 steps ({common.hardware()['label']})"
        f"; speedup {ratio:.1f}x",
        ["implementation", "median / iteration", "env steps/s", "speed vs reference"],
        rows,
    )

    # 2. sweep over tasks per iteration
    counts = [10] if quick else ([10, 100, 1000, 4096, 16384] if gpu else [10, 100, 1000])
    sweep, rows = [], []
    for n in counts:
        cfg = dataclasses.replace(base_cfg, tasks_per_iteration=n)
        once = jax_step_timer(env, cfg, host_log=False)
        first = compile_s if cfg == base_cfg else compile_seconds(once)  # compiled in part 1
        t = common.time_call(once, repeats=repeats if n < 1000 or gpu else 3)
        rate = steps_per_iteration(env, cfg) / t["median_s"]
        sweep.append(
            {
                "tasks": n,
                "timing": t,
                "first_call_s": first,
                "env_steps_per_s": rate,
                "speedup_vs_reference_throughput": rate / (n_steps / ref_t["median_s"]),
            }
        )
        rows.append(
            [
                n,
                common.fmt_s(t["median_s"]),
                common.fmt_rate(rate),
                f"{sweep[-1]['speedup_vs_reference_throughput']:.0f}x",
                f"{first:.1f} s",
            ]
        )
    record["task_sweep"] = sweep
    record["task_sweep_table"] = common.print_table(
        "meta-iteration vs tasks per iteration (25 rollouts x 2 phases x 10 steps per task, "
        "second-order update and Adam included)",
        ["tasks", "median / iteration", "env steps/s", "vs reference steps/s", "first call (compile)"],
        rows,
    )

    # 3. the dataset log at the largest task count
    n = counts[-1]
    cfg_all = dataclasses.replace(base_cfg, tasks_per_iteration=n)
    cfg_small = dataclasses.replace(cfg_all, log_rollouts_per_phase=2)
    variants: list[dict[str, Any]] = []
    once_a = jax_step_timer(env, cfg_all, host_log=False)
    once_b = jax_step_timer(env, cfg_all, host_log=True)
    once_c = jax_step_timer(env, cfg_small, host_log=False)
    once_d = jax_step_timer(env, cfg_small, host_log=True)
    reps = repeats if gpu or n < 1000 else 3
    for label, cfg, fn, host in (
        ("all 25 rollouts/phase logged, log left on device", cfg_all, once_a, False),
        ("all 25 rollouts/phase logged, device_get(log)", cfg_all, once_b, True),
        ("log_rollouts_per_phase=2, log left on device", cfg_small, once_c, False),
        ("log_rollouts_per_phase=2, device_get(log)", cfg_small, once_d, True),
    ):
        common.block(fn())
        variants.append(
            {
                "variant": label,
                "log_rollouts_per_phase": cfg.log_rollouts_per_phase,
                "host_copy": host,
                "log_bytes": log_bytes(env, cfg),
                "timing": common.time_call(fn, repeats=reps),
            }
        )
    base = variants[0]["timing"]["median_s"]
    rows = [
        [
            v["variant"],
            f"{v['log_bytes'] / 1e6:.1f} MB",
            common.fmt_s(v["timing"]["median_s"]),
            f"{v['timing']['median_s'] / base:.2f}x",
        ]
        for v in variants
    ]
    record["logging"] = {
        "tasks": n,
        "variants": variants,
        "ratio_small_log_host_vs_no_host": variants[3]["timing"]["median_s"] / base,
        "ratio_full_log_host_vs_no_host": variants[1]["timing"]["median_s"] / base,
    }
    record["logging_table"] = common.print_table(
        f"dataset-log cost at {n} tasks per iteration",
        ["variant", "log per iteration", "median / iteration", "vs log on device"],
        rows,
    )

    # 4. cartpole
    cp_env = mw.make("cartpole")
    cp_cfg = REFERENCE_CONFIGS["cartpole_norml"]
    once = jax_step_timer(cp_env, cp_cfg, host_log=False)
    first = compile_seconds(once)
    t = common.time_call(once, repeats=3 if quick else 5)
    reps, warmup = (1, 0) if quick else (3, 1)
    ref_init = time_reference(cp_env, cp_cfg, repeats=reps, warmup=warmup)
    ref_full = time_reference(cp_env, cp_cfg, repeats=reps, warmup=warmup, terminate=False)
    rate = steps_per_iteration(cp_env, cp_cfg) / t["median_s"]
    record["cartpole"] = {
        "config": dataclasses.asdict(cp_cfg),
        "timing": t,
        "first_call_s": first,
        "env_steps_per_s": rate,
        "horizon": cp_env.horizon,
        "sequential_reference_initial_policy": ref_init,
        "sequential_reference_full_horizon": ref_full,
        "speedup_initial_policy": ref_init["median_s"] / t["median_s"],
        "speedup_full_horizon": ref_full["median_s"] / t["median_s"],
    }
    ratio_text = lambda ref: f"{ref['median_s'] / t['median_s']:.1f}x"
    record["cartpole_table"] = common.print_table(
        f"meta-iteration, cartpole reference config ({cp_cfg.tasks_per_iteration} tasks x "
        f"{cp_cfg.rollouts_per_task} rollouts x 2 phases x horizon {cp_env.horizon}; the jitted "
        "step always scans the horizon, masking steps after termination)",
        ["implementation", "median / iteration", "speed of the jitted step vs it"],
        [
            ["MetaTrainer.step (jit)", common.fmt_s(t["median_s"]), "1x"],
            [
                "sequential, untrained policy (episodes end early)",
                common.fmt_s(ref_init["median_s"]),
                ratio_text(ref_init),
            ],
            [
                "sequential, episodes to the horizon (a trained policy's work)",
                common.fmt_s(ref_full["median_s"]),
                ratio_text(ref_full),
            ],
        ],
    )
    common.write_record(out, "meta_iteration", record, quick)
    return record


if __name__ == "__main__":
    common.main(run, __doc__.splitlines()[0])
