"""The brax face of the Walker (``BraxWalker``) driven through ``brax.envs.wrappers.training.wrap``.

One wrapped env (4 tasks, ``episode_length=3``) is compiled once per module and shared: shapes,
task-dependent dynamics, agreement with ``WalkerEnv.step`` on the same task and state, and
auto-reset on the horizon and on termination. ``test_ppo_runs`` runs brax's PPO trainer for a
few steps (4 envs, 80 env steps, an evaluation before and after) through
``compat_device_put_replicated``; about 25 s on a 2-core CPU, mostly compilation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env
from brax.envs.wrappers import training

from mwcnp_jax.envs.walker import WalkerEnv, WalkerParams
from mwcnp_jax.envs.walker.brax_env import (
    BraxWalker,
    compat_device_put_replicated,
    tiled_task_ids,
    walker_randomization_fn,
)
from mwcnp_jax.envs.walker.env import resolve_backend

TASK_IDS = np.array([0, 1, 2, 3])
EPISODE_LENGTH = 3


@pytest.fixture(scope="module")
def setup():
    env = BraxWalker()
    wrapped = training.wrap(
        env,
        episode_length=EPISODE_LENGTH,
        action_repeat=1,
        randomization_fn=walker_randomization_fn(env, TASK_IDS),
    )
    reset = jax.jit(wrapped.reset)
    step = jax.jit(wrapped.step)
    # The same reset key in every env: all tasks start from the same state.
    state0 = reset(jnp.stack([jax.random.PRNGKey(7)] * len(TASK_IDS)))
    actions = jax.random.uniform(
        jax.random.PRNGKey(1), (EPISODE_LENGTH + 1, 1, 6), minval=-1, maxval=1
    ) * jnp.ones((len(TASK_IDS), 1))
    states = [state0]
    for t in range(EPISODE_LENGTH + 1):
        states.append(step(states[-1], actions[t]))
    return env, wrapped, step, states, actions


def test_interface_and_shapes(setup):
    env, wrapped, _, states, _ = setup
    assert isinstance(env, Env) and wrapped.unwrapped is env
    assert (env.observation_size, env.action_size) == (17, 6)
    # The engine the steps really use: the walker's, "auto" resolved for this process.
    assert env.backend == env.walker.resolved_backend == resolve_backend("auto")
    assert BraxWalker(WalkerEnv(backend="mjx")).backend == "mjx"
    assert wrapped.observation_size == 17 and wrapped.action_size == 6
    assert isinstance(env.sys, WalkerParams) and env.sys.body_mass.shape == (8,)
    n = len(TASK_IDS)
    for state in states:
        assert state.obs.shape == (n, 17) and state.obs.dtype == jnp.float32
        assert state.reward.shape == (n,) and state.done.shape == (n,)
        assert state.pipeline_state.qpos.shape == (n, 9)
        assert state.info["steps"].shape == (n,)
        assert np.isfinite(np.asarray(state.obs)).all()
    # The unwrapped env's sys is restored after tracing under the randomisation wrapper.
    np.testing.assert_array_equal(env.sys.body_mass, np.ones(8))


def test_tasks_give_different_dynamics(setup):
    _, _, _, states, _ = setup
    obs0 = np.asarray(states[0].obs)
    np.testing.assert_array_equal(obs0, np.broadcast_to(obs0[0], obs0.shape))
    obs2 = np.asarray(states[2].obs)  # two steps, same actions, different tasks
    gaps = [np.abs(obs2[i] - obs2[j]).max() for i in range(4) for j in range(i + 1, 4)]
    assert min(gaps) > 1e-2, gaps


def test_matches_walker_step(setup):
    env, _, _, states, actions = setup
    params = env.walker.task_params(jnp.asarray(TASK_IDS))
    walker_step = jax.jit(jax.vmap(env.walker.step, in_axes=(None, 0, 0, 0)))
    for t in range(2):
        before, after = states[t], states[t + 1]
        ref = walker_step(jax.random.PRNGKey(0), before.pipeline_state, actions[t], params)
        np.testing.assert_allclose(after.obs, ref.obs, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(after.reward, ref.reward, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(after.done, np.asarray(ref.done, np.float32))
        for got, want in zip(jax.tree.leaves(after.pipeline_state), jax.tree.leaves(ref.state), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_auto_reset_at_horizon(setup):
    _, _, step, states, actions = setup
    assert not np.asarray(states[0].done).any()
    for t in range(1, EPISODE_LENGTH):
        assert not np.asarray(states[t].done).any(), t
    last = states[EPISODE_LENGTH]
    np.testing.assert_array_equal(last.done, np.ones(4))
    np.testing.assert_array_equal(last.info["truncation"], np.ones(4))
    np.testing.assert_array_equal(last.obs, last.info["first_obs"])
    np.testing.assert_array_equal(last.pipeline_state.qpos, last.info["first_pipeline_state"].qpos)
    np.testing.assert_allclose(last.info["episode_metrics"]["length"], EPISODE_LENGTH)
    after = states[EPISODE_LENGTH + 1]  # the first step of the new episode
    np.testing.assert_array_equal(after.info["steps"], np.ones(4))
    # From the reset state the first action of the first episode repeats its first step.
    again = step(last, actions[0])
    np.testing.assert_allclose(again.obs, states[1].obs, rtol=1e-6, atol=1e-6)


def test_auto_reset_on_termination(setup):
    _, _, step, states, actions = setup
    state = states[1]
    qpos = state.pipeline_state.qpos.at[0, 1].set(0.3)  # env 0's torso far below 0.8
    state = state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos))
    nxt = step(state, actions[1])
    np.testing.assert_array_equal(nxt.done, [1, 0, 0, 0])
    np.testing.assert_array_equal(nxt.info["truncation"], np.zeros(4))
    np.testing.assert_array_equal(nxt.obs[0], nxt.info["first_obs"][0])
    np.testing.assert_array_equal(nxt.obs[1:], states[2].obs[1:])


def test_registered_with_brax():
    import brax.envs

    walker = WalkerEnv(horizon=30)
    env = brax.envs.get_environment("mwcnp_walker", walker=walker, task_id=3)
    assert isinstance(env, BraxWalker) and env.walker is walker
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert state.obs.shape == (env.observation_size,)


def test_readme_brax_example(capsys):
    from test_readme_example import readme_example

    exec(compile(readme_example("brax"), "docs/quickstart.md", "exec"), {})
    assert capsys.readouterr().out.strip() == "(4, 17)"


def test_randomization_fn_batches():
    env = BraxWalker()
    randomize = walker_randomization_fn(env, [5, 9])
    params, in_axes = randomize(env.sys)
    assert params.body_mass.shape == (2, 8)
    assert jax.tree.leaves(in_axes) == [0, 0, 0, 0]
    tiled, _ = randomize(env.sys, rng=jax.random.split(jax.random.PRNGKey(0), 5))
    np.testing.assert_array_equal(tiled_task_ids([5, 9], 5), [5, 9, 5, 9, 5])
    want = env.walker.task_params(jnp.array([5, 9, 5, 9, 5]))
    for got, ref in zip(jax.tree.leaves(tiled), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-6)
    one = BraxWalker(task_id=9)
    np.testing.assert_allclose(one.sys.body_mass, want.body_mass[1], rtol=1e-6)


def test_compat_device_put_replicated():
    had_before = "device_put_replicated" in vars(jax)
    tree = {"a": jnp.arange(3.0), "b": jnp.ones((2, 2))}
    with compat_device_put_replicated():
        devices = jax.local_devices()
        out = jax.device_put_replicated(tree, devices)
    assert ("device_put_replicated" in vars(jax)) == had_before
    assert out["a"].shape == (len(devices), 3) and out["b"].shape == (len(devices), 2, 2)
    assert out["a"].sharding.mesh.axis_names == ("i",)  # brax's pmap axis name
    doubled = jax.pmap(lambda t: jax.tree.map(lambda x: 2 * x, t))(out)
    np.testing.assert_array_equal(doubled["a"][0], 2 * np.arange(3.0))
    np.testing.assert_array_equal(out["a"].addressable_shards[0].data.squeeze(0), np.arange(3.0))


@pytest.mark.slow
def test_ppo_runs():
    from brax.training.agents.ppo import train as ppo

    env = BraxWalker()
    progress = []
    with compat_device_put_replicated():
        make_policy, params, metrics = ppo.train(
            env,
            num_timesteps=80,
            num_envs=4,
            episode_length=10,
            batch_size=4,
            num_minibatches=1,
            unroll_length=5,
            num_updates_per_batch=1,
            num_evals=2,
            num_eval_envs=4,
            seed=0,
            randomization_fn=walker_randomization_fn(env, [0, 1, 2, 3]),
            progress_fn=lambda step, m: progress.append((step, m)),
        )
    assert "device_put_replicated" not in vars(jax)
    assert [step for step, _ in progress] == [0, 80]
    assert all(np.isfinite(m["eval/episode_reward"]) for _, m in progress)
    assert np.isfinite(metrics["training/entropy_loss"])
    policy = make_policy(params, deterministic=True)
    obs = env.reset(jax.random.PRNGKey(0)).obs
    action, _ = policy(obs, jax.random.PRNGKey(1))
    assert action.shape == (6,) and np.isfinite(np.asarray(action)).all()
