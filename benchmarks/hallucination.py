"""Imagined-rollout throughput: ``imagined_rollout`` driven by the CNP, vmapped over tasks x rollouts.

Each task has a task latent (random here: the cost does not depend on its value) and runs
``rollouts`` imagined rollouts from one initial observation with the stochastic NoRML policy
(2 x 50 tanh); every step is one policy forward, one CNP decoder forward and a Gaussian sample
(``CNP.sample_transition``, which also gives the termination head's prediction), then the environment's reward and termination rules on the
predicted observation. Dimensions: the point agent (obs 2, act 2, horizon 10) and the Walker
(obs 17, act 6, horizon 1000; its reward/termination rules written here so that mujoco is not
needed). The whole batch is one jitted call; the scan runs every step even after termination
(masked), so the cost is independent of the model's predictions.

    python -m benchmarks.hallucination [--quick] [--out DIR]
"""

from __future__ import annotations

import dataclasses
import time
from typing import ClassVar

import jax
import jax.numpy as jnp

import mwcnp_jax as mw
from benchmarks import common
from benchmarks.cnp_throughput import synthetic
from mwcnp_jax.cnp import CNP, CNPConfig
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.norml import REFERENCE_CONFIGS, init_meta_params, make_networks
from mwcnp_jax.rollout import imagined_rollout


@dataclasses.dataclass(frozen=True)
class WalkerDims(Environment):
    """The Walker's dimensions and observation-level reward/termination rules, no physics."""

    name: ClassVar[str] = "walker_dims"
    obs_dim: ClassVar[int] = 17
    act_dim: ClassVar[int] = 6
    horizon: int = 1000

    n_tasks = 2  # one target task, one left for meta-training (validate)
    target_task_ids = (0,)

    def task_params(self, task_ids):
        raise NotImplementedError("imagination only")

    def reset(self, key, params):
        raise NotImplementedError("imagination only")

    def step(self, key, state, action, params):
        raise NotImplementedError("imagination only")

    def describe_tasks(self, params):
        raise NotImplementedError("imagination only")

    def reward_from_obs(self, obs, action, next_obs):  # as mwcnp_jax/envs/walker/rules.py
        forward_velocity = 0.5 * (obs[..., 8] + next_obs[..., 8])
        return forward_velocity + 1.0 - 1e-3 * jnp.sum(jnp.square(action), axis=-1)

    def done_from_obs(self, next_obs):
        height, angle = next_obs[..., 0], next_obs[..., 1]
        return ~((height > 0.8) & (height < 2.0) & (angle > -1.0) & (angle < 1.0))


def make_hallucinate(env: Environment, n_rollouts: int, horizon: int, seed: int = 0):
    """A jitted ``(latents [tasks, latent], key) -> Transition [tasks, rollouts, T]`` and its inputs."""
    cfg = REFERENCE_CONFIGS["point_norml"]
    cnp = CNP(env.obs_dim, env.act_dim, CNPConfig())
    normalizer, _ = synthetic(env.obs_dim, env.act_dim, n_batches=4, per_batch=64)
    model = cnp.init(jax.random.PRNGKey(seed), normalizer)
    policy = init_meta_params(jax.random.PRNGKey(seed + 1), env, cfg).policy
    act = make_networks(env, cfg).act_fn(policy)
    initial_obs = jnp.zeros(env.obs_dim, jnp.float32)

    def per_task(latent, key):
        model_fn = lambda k, obs, a: cnp.sample_transition(model, latent, k, obs, a)
        keys = jax.random.split(key, n_rollouts)
        return jax.vmap(lambda k: imagined_rollout(env, model_fn, act, k, initial_obs, horizon))(keys)

    return jax.jit(lambda latents, key: jax.vmap(per_task)(latents, jax.random.split(key, len(latents))))


def measure(env, n_tasks, n_rollouts, horizon, repeats):
    fn = make_hallucinate(env, n_rollouts, horizon)
    latents = jax.random.normal(jax.random.PRNGKey(5), (n_tasks, CNPConfig().latent_dim))
    start = time.perf_counter()
    common.block(fn(latents, jax.random.PRNGKey(0)))
    first = time.perf_counter() - start
    counter = {"i": 0}

    def once():
        counter["i"] += 1
        return fn(latents, jax.random.PRNGKey(counter["i"]))

    t = common.time_call(once, repeats, warmup=0)
    steps = n_tasks * n_rollouts * horizon
    return {
        "tasks": n_tasks,
        "rollouts": n_rollouts,
        "horizon": horizon,
        "timing": t,
        "first_call_s": first,
        "imagined_steps": steps,
        "imagined_steps_per_s": steps / t["median_s"],
    }


def run(quick: bool = False, out=common.DEFAULT_OUT) -> dict:
    gpu = common.on_gpu()
    point, walker = mw.make("point"), WalkerDims()
    if quick:
        cases = [(point, 10, 25, 10), (walker, 10, 24, 20)]
    else:
        cases = [
            (point, 10, 25, 10),
            (point, 100, 25, 10),
            (point, 1000, 25, 10),
            (walker, 10, 24, 1000),
            (walker, 100, 24, 1000),
        ]
        if gpu:
            cases.insert(3, (point, 10000, 25, 10))
            cases.append((walker, 1000, 24, 1000))
    rows, results = [], []
    for env, n_tasks, n_rollouts, horizon in cases:
        big = n_tasks * n_rollouts * horizon >= 1_000_000
        r = measure(env, n_tasks, n_rollouts, horizon, repeats=3 if quick or (big and not gpu) else 10)
        r["env"] = env.name
        results.append(r)
        rows.append(
            [
                env.name,
                f"{n_tasks} x {n_rollouts}",
                horizon,
                common.fmt_s(r["timing"]["median_s"]),
                common.fmt_rate(r["imagined_steps_per_s"]),
                f"{r['first_call_s']:.1f} s",
            ]
        )
    record = {"api": "sample_transition", "cases": results}
    target = [r for r in results if r["env"] == "walker_dims" and r["tasks"] == 100 and r["horizon"] == 1000]
    if target:
        record["walker_100x24x1000_s"] = target[0]["timing"]["median_s"]
    record["table"] = common.print_table(
        f"imagined rollouts in the CNP ({common.hardware()['label']})",
        ["dims", "tasks x rollouts", "horizon", "median / batch", "imagined steps/s", "first call"],
        rows,
    )
    common.write_record(out, "hallucination", record, quick)
    return record


if __name__ == "__main__":
    common.main(run, __doc__.splitlines()[0])
