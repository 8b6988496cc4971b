"""The reference's rollout sampler: fixed windows of horizon steps with resets, completed
episodes only, the baseline's time and the returns restarting per episode."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from mwcnp_jax.envs.base import Environment, StepResult
from mwcnp_jax.norml import (
    REFERENCE_CONFIGS,
    MetaTrainer,
    NormlConfig,
    baseline_features,
    discounted_returns,
    real_advantages,
)
from mwcnp_jax.rollout import (
    batched_real_rollouts,
    episode_starts,
    first_episode,
    mean_episode_length,
    mean_episode_return,
    window_rollout,
)


@struct.dataclass
class CountdownParams:
    length: jax.Array  # [] int32: every episode fails after this many steps


@dataclasses.dataclass(frozen=True)
class CountdownEnv(Environment):
    """Observes the step count; fails after ``length`` steps; reward = the step's index + 1."""

    name: str = "countdown"
    obs_dim: int = 1
    act_dim: int = 1
    horizon: int = 10

    @property
    def n_tasks(self):
        return 20

    @property
    def target_task_ids(self):
        return (0,)

    def task_params(self, task_ids):
        return CountdownParams(jnp.asarray(task_ids, jnp.int32))

    def reset(self, key, params):
        return jnp.zeros((), jnp.int32), jnp.zeros(1)

    def step(self, key, state, action, params):
        count = state + 1
        return StepResult(
            count, count[None].astype(jnp.float32), count.astype(jnp.float32), count >= params.length
        )

    def reward_from_obs(self, obs, action, next_obs):
        return next_obs[..., 0]

    def done_from_obs(self, next_obs):
        return jnp.zeros(next_obs.shape[:-1], bool)

    def describe_tasks(self, params):
        return params.length


ENV = CountdownEnv()
ACT = lambda key, obs: jnp.zeros(1)


@pytest.mark.parametrize("length, n_completed", [(3, 9), (4, 8), (10, 10), (25, 10), (1, 10)])
def test_window_resets_after_every_episode_and_keeps_completed_ones(length, n_completed):
    rollout = window_rollout(ENV, CountdownParams(jnp.int32(length)), ACT, jax.random.PRNGKey(0))
    episode = min(length, ENV.horizon)  # the first episode ends by failure or at the horizon
    time = np.arange(ENV.horizon) % episode
    np.testing.assert_array_equal(rollout.time, time)
    np.testing.assert_array_equal(rollout.obs[:, 0], time)  # a reset after every end
    np.testing.assert_array_equal(rollout.mask, np.arange(ENV.horizon) < n_completed)
    np.testing.assert_array_equal(rollout.done, (time + 1 == length))
    n_episodes = n_completed // episode
    assert int(episode_starts(rollout).sum()) == n_episodes
    assert float(mean_episode_length(rollout)) == episode
    assert float(mean_episode_return(rollout)) == sum(range(1, episode + 1))
    first = first_episode(rollout)
    np.testing.assert_array_equal(first.mask, np.arange(ENV.horizon) < episode)


def test_returns_restart_per_episode():
    rollout = window_rollout(ENV, CountdownParams(jnp.int32(3)), ACT, jax.random.PRNGKey(0))
    got = discounted_returns(rollout.reward, rollout.mask, 0.5, rollout.time == 0)
    one = [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3]
    np.testing.assert_allclose(got, one * 3 + [0], rtol=1e-6)


def test_baseline_time_feature_restarts_per_episode():
    rollout = window_rollout(ENV, CountdownParams(jnp.int32(4)), ACT, jax.random.PRNGKey(0))
    features = baseline_features(rollout.obs[None], rollout.time[None], ENV.horizon)[0]
    np.testing.assert_allclose(features[:, 3], (np.arange(10) % 4) / 10)


def split_into_episodes(row):
    """A window row -> one row per kept episode, each padded to the window (episode layout)."""
    starts = np.flatnonzero(np.asarray(episode_starts(row)))
    ends = [*starts[1:], int(np.asarray(row.mask).sum())]
    rows = []
    for start, end in zip(starts, ends, strict=True):
        pick = lambda x, start=start, end=end: np.concatenate(
            [np.asarray(x)[start:end], np.zeros_like(np.asarray(x)[: ENV.horizon - (end - start)])]
        )
        rows.append(jax.tree_util.tree_map(pick, row))
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *rows), starts, ends


def test_advantages_of_a_window_equal_those_of_its_episodes_as_rows():
    """Baseline fit and returns see a window exactly as the same episodes one per row."""
    cfg = dataclasses.replace(REFERENCE_CONFIGS["cartpole_maml"], gamma=0.9)
    rows = jax.vmap(lambda k: window_rollout(ENV, CountdownParams(jnp.int32(3)), ACT, k))(
        jax.random.split(jax.random.PRNGKey(0), 2)
    )
    advantages = jax.jit(lambda batch: real_advantages(batch, cfg, ENV.horizon))
    window = advantages(rows)
    one = jax.tree_util.tree_map(lambda x: x[0], rows)
    episodes, starts, ends = split_into_episodes(one)
    both = jax.tree_util.tree_map(
        lambda a, b: jnp.concatenate([a, b]), episodes, episodes
    )  # rows 0 and 1 are alike
    per_episode = advantages(both)
    for i, (start, end) in enumerate(zip(starts, ends, strict=True)):
        np.testing.assert_allclose(window[0, start:end], per_episode[i, : end - start], rtol=1e-4, atol=1e-4)
    assert float(window[0, 9]) == 0.0  # the unfinished episode


def test_batched_windows_vmap_over_tasks():
    params = CountdownParams(jnp.array([3, 4, 10], jnp.int32))
    batch = batched_real_rollouts(
        ENV, params, lambda p: ACT, None, jax.random.PRNGKey(0), 2, sampler="window"
    )
    assert batch.mask.shape == (3, 2, 10)
    np.testing.assert_array_equal(batch.mask.sum(-1), [[9, 9], [8, 8], [10, 10]])
    np.testing.assert_array_equal(jax.vmap(mean_episode_length)(batch), [3, 4, 10])


@pytest.mark.slow
def test_meta_training_step_with_the_window_sampler():
    from mwcnp_jax.envs.cartpole import CartpoleEnv

    env = CartpoleEnv(horizon=40, observation="reference", failure_reward=0.0)
    cfg = dataclasses.replace(
        REFERENCE_CONFIGS["cartpole_norml"], tasks_per_iteration=2, rollouts_per_task=3, sampler="window"
    )
    trainer = MetaTrainer(env, cfg)
    state, metrics, log = jax.jit(trainer.step)(trainer.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    assert log.mask.shape == (2, 6, 40)
    assert all(np.isfinite(float(v)) for v in jax.tree_util.tree_leaves(metrics))
    assert 1.0 <= float(metrics["pre_update_return"]) < 40
    with pytest.raises(ValueError, match="norml.sampler"):
        NormlConfig(sampler="windows")


@pytest.mark.slow
def test_evaluation_adapts_oracle_from_windows_and_the_others_from_the_first_episode():
    """ORACLE's real rollouts are windows; NORML-1's and the CNP's context is the first episode
    of the first window, cut to the context size."""
    from mwcnp_jax.adapt import EvalConfig, Evaluator
    from mwcnp_jax.cnp import CNP, CNPConfig, Normalizer

    cfg = dataclasses.replace(REFERENCE_CONFIGS["cartpole_dr"], sampler="window", log_std_init=0.5)
    from mwcnp_jax.envs.cartpole import CartpoleEnv

    env = CartpoleEnv(horizon=60, observation="reference", failure_reward=0.0)
    cnp = CNP(4, 1, CNPConfig(encoder_hidden=(8,), latent_dim=4, decoder_hidden=(8,)))
    model = cnp.init(jax.random.PRNGKey(0), Normalizer.identity(4, 1))
    params = MetaTrainer(env, cfg).init(jax.random.PRNGKey(1)).params
    evaluator = Evaluator(env, cfg, cnp, EvalConfig(n_adaptation_rollouts=4))
    task = jax.tree_util.tree_map(lambda x: x[0], env.task_params(jnp.array([10])))
    adaptation_rollouts = jax.jit(lambda *args: evaluator.adaptation_rollouts(*args, n_context=50))
    real, one_real, imagined, _ = adaptation_rollouts(params, model, task, jax.random.PRNGKey(2))
    assert real.mask.shape == (4, 60) and imagined.mask.shape == (3, 60)
    assert (
        int(episode_starts(real).sum()) > 4
    )  # the strongly exploring policy fails often: windows hold several episodes
    first_length = int(np.argmax(np.asarray(real.time[0, 1:]) == 0)) + 1
    np.testing.assert_array_equal(one_real.mask[0], np.arange(60) < min(first_length, 50))
    np.testing.assert_array_equal(one_real.obs[0], real.obs[0])
