import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwcnp_jax.cnp import (
    CNP,
    CNPConfig,
    CNPTrainer,
    ContextBatch,
    fit_normalizer,
    sample_batch,
    to_device_dataset,
)
from mwcnp_jax.networks import MLP, CNPDecoder, ConcatDense

CFG = CNPConfig(
    encoder_hidden=(64, 64),
    latent_dim=32,
    decoder_hidden=(64,),
    batch_tasks=16,
    max_context=10,
    n_targets=16,
    learning_rate=3e-3,
)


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


@pytest.mark.slow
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
    np.testing.assert_allclose(
        cnp.latent(model, context), cnp.latent(model, first_three), rtol=1e-5, atol=1e-6
    )
    mean, std = cnp.predict(model, cnp.latent(model, context), obs, obs)
    assert mean.shape == (6, 2) and bool(jnp.all(std > 0))


def test_config_validation():
    with pytest.raises(ValueError, match="min_context=5 exceeds cnp.max_context=2"):
        dataclasses.replace(CFG, min_context=5, max_context=2)
    with pytest.raises(ValueError, match="batch_tasks must be positive"):
        dataclasses.replace(CFG, batch_tasks=-1)
    with pytest.raises(ValueError, match="compute_dtype must be one of"):
        dataclasses.replace(CFG, compute_dtype="float16")


def test_concat_dense_is_dense_on_the_concatenation():
    targets = jax.random.normal(jax.random.PRNGKey(0), (5, 3))
    latent = jax.random.normal(jax.random.PRNGKey(1), (4,))
    split = ConcatDense(7)
    params = split.init(jax.random.PRNGKey(2), (targets, latent))
    dense_params = nn.Dense(7).init(jax.random.PRNGKey(2), jnp.zeros(7))
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(dense_params)
    np.testing.assert_array_equal(params["params"]["kernel"], dense_params["params"]["kernel"])
    concatenated = jnp.concatenate([targets, jnp.broadcast_to(latent, (5, 4))], -1)
    np.testing.assert_allclose(
        split.apply(params, (targets, latent)), nn.Dense(7).apply(params, concatenated), rtol=1e-5, atol=1e-6
    )


def test_mlp_reads_a_numpy_array_as_one_input():
    mlp = MLP((4,), 2)
    x = np.ones((5, 3), np.float32)
    params = mlp.init(jax.random.PRNGKey(0), jnp.asarray(x))
    np.testing.assert_array_equal(mlp.apply(params, x), mlp.apply(params, jnp.asarray(x)))


def test_decoder_reads_one_latent_for_many_queries():
    decoder = CNPDecoder(obs_dim=2, hidden=(16,))
    obs, action = jnp.ones((6, 2)), jnp.full((6, 2), 0.5)
    latent = jax.random.normal(jax.random.PRNGKey(0), (8,))
    params = decoder.init(jax.random.PRNGKey(1), obs, action, latent)
    once = decoder.apply(params, obs, action, latent)
    copied = decoder.apply(params, obs, action, jnp.broadcast_to(latent, (6, 8)))
    for a, b in zip(once, copied, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_bfloat16_compute_keeps_float32_parameters_and_losses(cnp_data):
    normalizer, train, _ = cnp_data
    f32, bf16 = CNP(2, 2, CFG), CNP(2, 2, dataclasses.replace(CFG, compute_dtype="bfloat16"))
    model = jax.jit(f32.init)(jax.random.PRNGKey(0), normalizer)
    assert jax.tree_util.tree_structure(
        jax.eval_shape(bf16.init, jax.random.PRNGKey(0), normalizer)
    ) == jax.tree_util.tree_structure(model)
    batch = jax.jit(sample_batch, static_argnums=2)(jax.random.PRNGKey(3), train, CFG)
    (nll32, bce32), (nll16, bce16) = jax.jit(f32.losses)(model, batch), jax.jit(bf16.losses)(model, batch)
    assert nll16.dtype == bce16.dtype == jnp.float32
    decode = lambda net, target: bf16.decoder.apply(net, target.obs, target.action, jnp.zeros(CFG.latent_dim))
    raw = jax.eval_shape(decode, model.net["decoder"], batch.target)
    assert raw[0].dtype == jnp.bfloat16
    assert float(nll16) != float(nll32)
    np.testing.assert_allclose([nll16, bce16], [nll32, bce32], rtol=0.05)
    grads = jax.jit(jax.grad(bf16.loss))(model, batch)
    assert all(g.dtype == jnp.float32 for g in jax.tree_util.tree_leaves(grads.net))


def test_noise_scale_zero_follows_the_predicted_mean_and_one_samples_around_it(cnp_data):
    normalizer, _, _ = cnp_data
    cnp = CNP(2, 2, CFG)
    model = jax.jit(cnp.init)(jax.random.PRNGKey(0), normalizer)
    latent = jnp.linspace(-1.0, 1.0, CFG.latent_dim)
    obs, action = jnp.ones((64, 2)), jnp.zeros((64, 2))
    mean, std = jax.jit(cnp.predict)(model, latent, obs, action)
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    sample = jax.jit(
        jax.vmap(
            lambda k, o, a, s: cnp.sample_transition(model, latent, k, o, a, s)[0], in_axes=(0, 0, 0, None)
        )
    )
    np.testing.assert_allclose(sample(keys, obs, action, 0.0), mean, rtol=1e-6, atol=1e-6)
    z = (sample(keys, obs, action, 1.0) - mean) / std
    assert 0.5 < float(jnp.std(z)) < 1.5  # unit-scale noise around the mean
    np.testing.assert_allclose(sample(keys, obs, action, 0.5) - mean, 0.5 * z * std, rtol=1e-4, atol=1e-5)
