import math

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer, ContextBatch, fit_normalizer, to_device_dataset
from mwcnp_jax.envs.cartpole import CartpoleEnv, CartpoleParams, CartpoleState
from mwcnp_jax.rollout import real_rollout


@pytest.fixture(scope="module")
def env():
    return CartpoleEnv()


def gym_step(gym_env, state, force):
    """gymnasium's CartPole physics for a continuous force (its force_mag set to |force|)."""
    gym_env.state = np.array(state, np.float64)
    gym_env.force_mag = abs(float(force))
    gym_env.steps_beyond_terminated = None
    obs, reward, terminated, _, _ = gym_env.step(1 if force >= 0 else 0)
    return obs, reward, terminated


def test_physics_matches_gymnasium_step_for_step(env):
    gym_env = gymnasium.make("CartPole-v1").unwrapped
    gym_env.reset(seed=0)
    step = jax.jit(env.step)
    rng = np.random.default_rng(0)
    params = CartpoleParams(jnp.float32(0.0))
    for _ in range(100):
        state = rng.uniform([-2, -2, -0.2, -2], [2, 2, 0.2, 2]).astype(np.float32)
        action = rng.uniform(-1.5, 1.5, 1).astype(np.float32)
        result = step(jax.random.PRNGKey(0), CartpoleState(jnp.asarray(state)), jnp.asarray(action), params)
        want, reward, terminated = gym_step(gym_env, state, 10.0 * np.clip(action[0], -1, 1))
        np.testing.assert_allclose(result.obs, want, rtol=1e-5, atol=1e-5)
        assert float(result.reward) == reward == 1.0
        assert bool(result.done) == terminated


def test_trajectory_follows_gymnasium(env):
    """A whole episode under one force sequence, compared state by state."""
    gym_env = gymnasium.make("CartPole-v1").unwrapped
    gym_env.reset(seed=0)
    params = CartpoleParams(jnp.float32(0.0))
    state, _ = env.reset(jax.random.PRNGKey(3), params)
    gym_state = np.asarray(state.physics, np.float64)
    forces = 0.3 * np.sin(np.arange(60) / 4.0)
    for a in forces:
        result = env.step(None, state, jnp.array([a], jnp.float32), params)
        gym_state, _, terminated = gym_step(gym_env, gym_state, 10.0 * a)
        np.testing.assert_allclose(result.state.physics, gym_state, rtol=1e-4, atol=1e-4)
        assert bool(result.done) == terminated
        state = result.state
        if terminated:
            break


def test_bias_reaches_only_the_observation(env):
    act = lambda key, obs: jnp.array([0.4])  # open loop: the same actions whatever is observed
    key = jax.random.PRNGKey(7)
    low, high = env.task_params(jnp.array([0, 4999])).bias
    a = real_rollout(env, CartpoleParams(low), act, key)
    b = real_rollout(env, CartpoleParams(high), act, key)
    np.testing.assert_array_equal(a.reward, b.reward)
    np.testing.assert_array_equal(a.done, b.done)
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_allclose(b.obs[:, [0, 1, 3]], a.obs[:, [0, 1, 3]])
    np.testing.assert_allclose(b.obs[:, 2] - a.obs[:, 2], float(high - low), atol=1e-5)
    assert math.isclose(float(high), math.radians(8.0), rel_tol=1e-6)


def test_termination_uses_the_true_angle(env):
    still = jnp.array([0.0])
    near = CartpoleState(jnp.array([0.0, 0.0, math.radians(11.5), 0.0], jnp.float32))
    beyond = CartpoleState(jnp.array([0.0, 0.0, math.radians(12.5), 0.0], jnp.float32))
    # observed 16.5 deg but truly 11.5: not done; observed 7.5 deg but truly 12.5: done
    assert not bool(env.step(None, near, still, CartpoleParams(jnp.float32(math.radians(5)))).done)
    assert bool(env.step(None, beyond, still, CartpoleParams(jnp.float32(math.radians(-5)))).done)
    # the observation-only rule applies what is certain whatever the hidden bias
    assert bool(env.done_from_obs(jnp.array([2.5, 0.0, 0.0, 0.0])))
    assert bool(env.done_from_obs(jnp.array([0.0, 0.0, math.radians(-20.5), 0.0])))
    assert not bool(env.done_from_obs(jnp.array([0.0, 0.0, math.radians(19.5), 0.0])))


@pytest.mark.slow
def test_cnp_termination_head_learns_when_episodes_end(env):
    """Random-policy episodes end within tens of steps; the head must single out their ends."""
    ids = jnp.arange(0, 5000, 50)
    params = env.task_params(ids)
    act = lambda key, obs: jax.random.uniform(key, (1,), minval=-1, maxval=1)
    keys = jax.random.split(jax.random.PRNGKey(0), (len(ids), 8))
    rollouts = jax.jit(jax.vmap(lambda p, ks: jax.vmap(lambda k: real_rollout(env, p, act, k, 60))(ks)))(
        params, keys
    )
    flat = lambda x: np.asarray(x).reshape(len(ids), -1, *x.shape[3:])
    obs, action, next_obs, mask = map(flat, (rollouts.obs, rollouts.action, rollouts.next_obs, rollouts.mask))
    done = flat(rollouts.done) & mask
    cfg = CNPConfig(
        encoder_hidden=(64, 64),
        latent_dim=32,
        decoder_hidden=(64, 64),
        batch_tasks=32,
        max_context=20,
        n_targets=64,
        learning_rate=3e-3,
    )
    cnp = CNP(4, 1, cfg)
    trainer = CNPTrainer(cnp)
    data = to_device_dataset(obs, action, next_obs, mask, done)
    state = trainer.init(jax.random.PRNGKey(1), fit_normalizer(obs, action, next_obs, mask))
    state, _ = jax.jit(trainer.run, static_argnums=3)(state, jax.random.PRNGKey(2), data, 600)
    context = ContextBatch(*map(jnp.asarray, (obs, action, next_obs, mask)))
    latents = jax.vmap(cnp.latent, in_axes=(None, 0))(state.model, context)  # one per task
    prob = np.asarray(
        jax.vmap(cnp.termination_prob, in_axes=(None, 0, 0, 0))(state.model, latents, obs, action)
    )
    at_ends, elsewhere = prob[done], prob[mask & ~done]
    # Ranking, not a 0.5 threshold: ends are 3.5% of the steps, and how many cross 0.5 after
    # 600 steps swings with the initial weights (recall 0.10-0.56 over 5 seeds, AUC 0.978-0.989).
    # AUC: P(an end scores above another step), ties counted half (the Mann-Whitney U statistic)
    auc = stats.mannwhitneyu(at_ends, elsewhere).statistic / (len(at_ends) * len(elsewhere))
    assert auc > 0.95
    assert at_ends.mean() > 10 * elsewhere.mean(), (at_ends.mean(), elsewhere.mean())


def reference_normalised(sensed: np.ndarray) -> np.ndarray:
    """The reference's RangeNormalize of a sensed state, computed as it did: a float64 reading
    against gym's float32 CartPole bounds (twice the termination limits; float32 max for the
    velocities), ``2 (o - low) / (high - low) - 1``."""
    high = np.array(
        [2 * 2.4, np.finfo(np.float32).max, 2 * (12 * 2 * math.pi / 360), np.finfo(np.float32).max],
        np.float32,
    )
    low = -high
    with np.errstate(over="ignore"):
        span = high - low  # float32: overflows for the velocities
    assert np.isinf(span[[1, 3]]).all() and np.isfinite(span[[0, 2]]).all()
    return 2 * (np.asarray(sensed, np.float64) - low) / span - 1


def test_reference_observation_matches_the_reference_normalisation():
    """reset and step observe exactly what the reference policy saw: positions scaled by the
    bounds, both velocities at -1 (the overflow), for any bias."""
    env = CartpoleEnv(observation="reference")
    rng = np.random.default_rng(1)
    step = jax.jit(env.step)
    for bias in np.radians([-8.0, 0.0, 3.3]).astype(np.float32):
        params = CartpoleParams(jnp.float32(bias))
        state, obs = env.reset(jax.random.PRNGKey(int(rng.integers(100))), params)
        sensed = np.asarray(state.physics, np.float64) + [0, 0, bias, 0]
        np.testing.assert_allclose(obs, reference_normalised(sensed), atol=1e-6)
        for _ in range(20):
            state = CartpoleState(jnp.asarray(rng.uniform([-2, -3, -0.2, -3], [2, 3, 0.2, 3]), jnp.float32))
            result = step(None, state, jnp.asarray(rng.uniform(-1, 1, 1), jnp.float32), params)
            sensed = np.asarray(result.state.physics, np.float64) + [0, 0, bias, 0]
            want = reference_normalised(sensed)
            np.testing.assert_allclose(result.obs, want, atol=1e-6)
            assert np.all(np.asarray(result.obs)[[1, 3]] == -1.0) and np.all(want[[1, 3]] == -1.0)
    assert env.obs_dim == 4 and obs.shape == (4,)


def test_scaled_observation_keeps_the_velocities():
    sensed = jnp.array([1.2, -0.7, 0.1, 2.5])
    full, scaled = (CartpoleEnv(observation=m) for m in ("full", "scaled"))
    state = CartpoleState(sensed)
    params = CartpoleParams(jnp.float32(0.0))
    a, b = full.step(None, state, jnp.zeros(1), params), scaled.step(None, state, jnp.zeros(1), params)
    np.testing.assert_allclose(np.asarray(b.obs)[[1, 3]], np.asarray(a.obs)[[1, 3]])
    np.testing.assert_allclose(
        np.asarray(b.obs)[[0, 2]], reference_normalised(np.asarray(a.obs))[[0, 2]], atol=1e-6
    )


@pytest.mark.parametrize("observation", ["reference", "scaled"])
def test_termination_from_observation_reads_through_the_scaling(observation):
    """The certain part of the rule fires on the same sensed states whatever the observation."""
    env, full = CartpoleEnv(observation=observation), CartpoleEnv()
    rng = np.random.default_rng(2)
    sensed = jnp.asarray(rng.uniform([-3, -2, -0.45, -2], [3, 2, 0.45, 2], (400, 4)), jnp.float32)
    from mwcnp_jax.envs.cartpole import observe

    want = np.asarray(full.done_from_obs(sensed))
    got = np.asarray(env.done_from_obs(observe(sensed, observation)))
    assert 0.2 < want.mean() < 0.8
    np.testing.assert_array_equal(got, want)


def test_failure_reward_is_paid_on_the_failing_step_only():
    env = CartpoleEnv(failure_reward=0.0, observation="reference")
    params = CartpoleParams(jnp.float32(0.0))
    rollout = real_rollout(env, params, lambda key, obs: jnp.array([1.0]), jax.random.PRNGKey(0))
    n = int(rollout.mask.sum())
    assert bool(rollout.done[n - 1]) and n < env.horizon
    np.testing.assert_array_equal(rollout.reward[:n], [1.0] * (n - 1) + [0.0])
    ones = real_rollout(CartpoleEnv(), params, lambda key, obs: jnp.array([1.0]), jax.random.PRNGKey(0))
    np.testing.assert_array_equal(ones.mask, rollout.mask)
    assert float(ones.reward[n - 1]) == 1.0
