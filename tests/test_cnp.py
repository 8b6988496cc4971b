import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer, ContextBatch, fit_normalizer, to_device_dataset

CFG = CNPConfig(encoder_hidden=(64, 64), latent_dim=32, decoder_hidden=(64,), batch_tasks=16,
                max_context=10, n_targets=16, learning_rate=3e-3)


@pytest.fixture(scope="module")
def cnp_data(trained_state):
    """Task batches logged by tiny meta-training, split into training and held-out batches."""
    _, _, log = trained_state
    flat = lambda x: np.asarray(x).reshape(-1, x.shape[2] * x.shape[3], *x.shape[4:])
    obs, action, next_obs, mask = map(flat, (log.obs, log.action, log.next_obs, log.mask))
    normalizer = fit_normalizer(obs[:-8], action[:-8], next_obs[:-8], mask[:-8])
    train = to_device_dataset(obs[:-8], action[:-8], next_obs[:-8], mask[:-8])
    held_out = to_device_dataset(obs[-8:], action[-8:], next_obs[-8:], mask[-8:])
    return normalizer, train, held_out


def test_held_out_nll_falls_during_training(cnp_data):
    normalizer, train, held_out = cnp_data
    trainer = CNPTrainer(CNP(2, 2, CFG))
    state = trainer.init(jax.random.PRNGKey(0), normalizer)
    validate = jax.jit(trainer.validation_nll)
    before = float(validate(state.model, jax.random.PRNGKey(9), held_out))
    state, metrics = jax.jit(trainer.run, static_argnums=3)(state, jax.random.PRNGKey(1), train, 300)
    after = float(validate(state.model, jax.random.PRNGKey(9), held_out))
    assert after < before - 1.0, (before, after)
    assert int(state.step) == 300 and not bool(jnp.any(metrics["update_skipped"]))


def test_latent_is_the_mean_over_valid_context_only(cnp_data):
    normalizer, train, _ = cnp_data
    cnp = CNP(2, 2, CFG)
    model = cnp.init(jax.random.PRNGKey(0), normalizer)
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 2))
    context = ContextBatch(obs, obs * 0.3, obs + 0.1, jnp.array([1, 1, 1, 0, 0, 0], bool))
    first_three = ContextBatch(obs[:3], obs[:3] * 0.3, obs[:3] + 0.1, jnp.ones(3, bool))
    np.testing.assert_allclose(cnp.latent(model, context), cnp.latent(model, first_three), rtol=1e-5, atol=1e-6)
    mean, std = cnp.predict(model, cnp.latent(model, context), obs, obs)
    assert mean.shape == (6, 2) and bool(jnp.all(std > 0))


def test_config_validation():
    with pytest.raises(ValueError, match="min_context=5 exceeds cnp.max_context=2"):
        dataclasses.replace(CFG, min_context=5, max_context=2)
    with pytest.raises(ValueError, match="batch_tasks must be positive"):
        dataclasses.replace(CFG, batch_tasks=-1)
