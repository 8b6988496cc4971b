"""The multi-step CNP loss (``CNPConfig.rollout_steps``) and the episode runs it samples."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwcnp_jax.cnp import (
    CNP,
    CNPConfig,
    CNPTrainer,
    fit_normalizer,
    run_lengths,
    sample_batch,
    to_device_dataset,
)
from mwcnp_jax.networks import gaussian_log_prob

OBS, ACT = 3, 2
CFG = CNPConfig(
    encoder_hidden=(16,), latent_dim=8, decoder_hidden=(16,), batch_tasks=4, max_context=5, n_targets=6
)


@pytest.fixture(scope="module")
def episodes():
    """``[6, 3 * 8]`` task batches of 3 rollouts of 8 steps of a noisy linear system; the second
    rollout ends (``done``) at step 4, its later steps masked out."""
    rng = np.random.default_rng(0)
    batches, rollouts, steps = 6, 3, 8
    action = rng.normal(size=(batches, rollouts, steps, ACT)).astype(np.float32)
    obs = np.zeros((batches, rollouts, steps, OBS), np.float32)
    next_obs = np.zeros_like(obs)
    state = rng.normal(size=(batches, rollouts, OBS)).astype(np.float32)
    for t in range(steps):
        obs[:, :, t] = state
        state = 0.9 * state + 0.2 * np.tanh(action[:, :, t, :1]) + 0.05 * rng.normal(size=state.shape)
        next_obs[:, :, t] = state
    mask = np.ones((batches, rollouts, steps), bool)
    mask[:, 1, 5:] = False
    done = np.zeros_like(mask)
    done[:, 1, 4] = True
    flat = lambda x: x.reshape(batches, rollouts * steps, *x.shape[3:])
    obs, action, next_obs, mask, done = map(flat, (obs, action, next_obs, mask, done))
    return fit_normalizer(obs, action, next_obs, mask), to_device_dataset(obs, action, next_obs, mask, done)


def test_run_lengths_follow_episodes_and_stop_at_done_and_at_a_jump():
    obs = np.arange(6, dtype=np.float32)[None, :, None]
    next_obs = obs + 1
    next_obs[0, 3] = 9.0  # row 4 does not start where row 3 ended: a new episode
    mask = np.array([[1, 1, 1, 1, 1, 0]], bool)
    done = np.array([[0, 1, 0, 0, 0, 0]], bool)
    assert run_lengths(obs, next_obs, mask, done).tolist() == [[2, 1, 2, 1, 1, 0]]


def test_device_dataset_runs_cover_each_episode(episodes):
    _, data = episodes
    episode_runs = [*range(8, 0, -1), *range(5, 0, -1), *range(8, 0, -1)]
    assert np.asarray(data.run_length[0]).tolist() == [*episode_runs, 0, 0, 0]


@pytest.mark.slow
def test_one_step_setting_is_the_one_step_loss(episodes):
    normalizer, data = episodes
    cnp = CNP(OBS, ACT, CFG)
    model = cnp.init(jax.random.PRNGKey(0), normalizer)
    batch = sample_batch(jax.random.PRNGKey(1), data, CFG)
    assert batch.rollout is None

    def reference(context, target, done):  # the paper's loss of one task batch
        latent = cnp.latent(model, context)
        mu, sigma, logit = cnp._standardised_prediction(model, latent, target.obs, target.action)
        delta = (target.next_obs - target.obs - normalizer.delta_mean) / normalizer.delta_std
        nll = -gaussian_log_prob(mu, jnp.log(sigma), delta)
        bce = jnp.logaddexp(0.0, logit) - logit * done
        return jnp.mean(nll) + CFG.termination_weight * jnp.mean(bce)

    expected = jnp.mean(jax.vmap(reference)(batch.context, batch.target, batch.target_done))
    np.testing.assert_allclose(cnp.loss(model, batch), expected, rtol=1e-6)
    # the other rollout settings do nothing at one step: the same draws and training
    inert = dataclasses.replace(CFG, rollout_weight=3.0, rollout_noise=1.0)
    run = lambda cfg: jax.jit(CNPTrainer(CNP(OBS, ACT, cfg)).run, static_argnums=3)(
        CNPTrainer(CNP(OBS, ACT, cfg)).init(jax.random.PRNGKey(0), normalizer), jax.random.PRNGKey(2), data, 3
    )
    (a, loss_a), (b, loss_b) = run(CFG), run(inert)
    np.testing.assert_array_equal(loss_a["loss"], loss_b["loss"])
    jax.tree_util.tree_map(np.testing.assert_array_equal, a.model.net, b.model.net)


@pytest.mark.slow
def test_multi_step_loss_is_finite_and_adds_the_later_steps(episodes):
    normalizer, data = episodes
    cfg = dataclasses.replace(CFG, rollout_steps=3)
    cnp = CNP(OBS, ACT, cfg)
    model = cnp.init(jax.random.PRNGKey(0), normalizer)
    batch = sample_batch(jax.random.PRNGKey(1), data, cfg)
    one_step = sample_batch(jax.random.PRNGKey(1), data, CFG)
    jax.tree_util.tree_map(np.testing.assert_array_equal, batch._replace(rollout=None), one_step)
    assert batch.rollout.mask.shape == (4, 6, 2) and batch.rollout.next_obs.shape == (4, 6, 2, OBS)
    multi, single = float(cnp.loss(model, batch)), float(CNP(OBS, ACT, CFG).loss(model, one_step))
    assert np.isfinite(multi) and multi != single
    # steps past the episode's end do not count
    ended = batch._replace(rollout=batch.rollout._replace(mask=jnp.zeros_like(batch.rollout.mask)))
    np.testing.assert_allclose(cnp.loss(model, ended), single, rtol=1e-6)
    grads = jax.grad(lambda net: cnp.loss(dataclasses.replace(model, net=net), batch))(model.net)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
    # reparameterised noise in the imagined states changes the loss
    noisy = CNP(OBS, ACT, dataclasses.replace(cfg, rollout_noise=1.0))
    noisy_batch = sample_batch(jax.random.PRNGKey(1), data, noisy.cfg)
    assert float(noisy.loss(model, noisy_batch)) != multi
