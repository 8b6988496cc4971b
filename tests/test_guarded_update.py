"""The one guarded optimiser step (numerics.guarded_update) and the CNP benchmark's variants,
which must compute the library's loss on the library's batches."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from benchmarks import cnp_throughput as bench
from mwcnp_jax.cnp import CNP, CNPBatch, CNPConfig, CNPTrainer, sample_batch
from mwcnp_jax.numerics import guarded_update

PARAMS = {"w": jnp.array([1.0, -2.0]), "b": jnp.array(0.5)}
GRADS = {"w": jnp.array([0.3, 0.1]), "b": jnp.array(-0.2)}
CFG = CNPConfig(
    encoder_hidden=(16,),
    latent_dim=8,
    decoder_hidden=(16,),
    batch_tasks=4,
    min_context=3,
    max_context=5,
    n_targets=6,
)


def leaves_equal(a, b) -> bool:
    return all(
        np.array_equal(x, y)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    )


def test_finite_step_is_the_plain_optimiser_step():
    opt = optax.adam(0.1)
    state = opt.init(PARAMS)
    params, opt_state, skipped = guarded_update(opt, jnp.array(1.0), GRADS, state, PARAMS)
    updates, want_state = opt.update(GRADS, state, PARAMS)
    assert not bool(skipped)
    assert leaves_equal(params, optax.apply_updates(PARAMS, updates))
    assert leaves_equal(opt_state, want_state)
    assert not leaves_equal(params, PARAMS)


@pytest.mark.parametrize("where", ["gradient", "loss"])
def test_non_finite_step_keeps_params_and_optimiser_state(where):
    opt = optax.adam(0.1)
    state = opt.init(PARAMS)
    _, state, _ = guarded_update(opt, jnp.array(1.0), GRADS, state, PARAMS)  # a non-zero Adam state
    grads = {**GRADS, "w": GRADS["w"].at[1].set(jnp.nan)} if where == "gradient" else GRADS
    loss = jnp.array(jnp.inf if where == "loss" else 1.0)
    params, opt_state, skipped = guarded_update(opt, loss, grads, state, PARAMS)
    assert bool(skipped)
    assert leaves_equal(params, PARAMS) and leaves_equal(opt_state, state)


@pytest.fixture(scope="module")
def walker_dims_batch():
    normalizer, data = bench.synthetic(17, 6, n_batches=8, per_batch=16)
    trainer = CNPTrainer(CNP(17, 6, CFG))
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0), normalizer)
    return trainer, state, data, jax.jit(sample_batch, static_argnums=2)(jax.random.PRNGKey(3), data, CFG)


def test_cnp_update_on_a_nan_batch_is_skipped_and_counted(walker_dims_batch):
    trainer, state, _, batch = walker_dims_batch
    bad = CNPBatch(
        batch.context._replace(obs=batch.context.obs.at[0, 0, 0].set(jnp.nan)),
        batch.target,
        batch.target_done,
    )
    new_state, metrics = jax.jit(trainer.update)(state, bad)
    assert bool(metrics["update_skipped"]) and int(new_state.step) == int(state.step) + 1
    assert leaves_equal(new_state.model.net, state.model.net)
    _, metrics = jax.jit(trainer.update)(state, batch)
    assert not bool(metrics["update_skipped"])


def assert_library_loss_and_gradients(trainer, state, batch, loss_of_net):
    """``loss_of_net(net)`` and its gradients are ``CNP.loss``'s on ``batch``."""
    library = lambda net: trainer.cnp.loss(dataclasses.replace(state.model, net=net), batch)
    want, want_grad = jax.jit(jax.value_and_grad(library))(state.model.net)
    got, got_grad = jax.jit(jax.value_and_grad(loss_of_net))(state.model.net)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(got_grad), jax.tree_util.tree_leaves(want_grad), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_concatenated_latent_loss_is_the_library_loss(walker_dims_batch):
    trainer, state, _, batch = walker_dims_batch
    written_out = lambda net: bench.concatenated_latent_loss(
        trainer.cnp, net, state.model.normalizer, batch, jnp.float32
    )
    assert_library_loss_and_gradients(trainer, state, batch, written_out)


def test_fused_encoder_loss_is_the_library_loss(walker_dims_batch):
    """The Pallas encoder kernels (forward and recomputing backward), interpreted on this CPU;
    the test sizes exercise the padding (40 inputs, 8 latents, 3-5 context points, 4 tasks in
    blocks of 2 tasks per program)."""
    trainer, state, _, batch = walker_dims_batch
    fused = lambda net: bench.fused_encoder_loss(
        trainer.cnp, dataclasses.replace(state.model, net=net), batch, jnp.float32, 2, interpret=True
    )
    assert_library_loss_and_gradients(trainer, state, batch, fused)


def test_packed_gather_draws_the_library_batch(walker_dims_batch):
    trainer, _, data, batch = walker_dims_batch
    packed = bench.packed_sample_batch(
        jax.random.PRNGKey(3), bench.pack(data), data.n_valid, data.obs.shape[0], CFG, 17, 6
    )
    assert leaves_equal(packed, batch)


@pytest.mark.parametrize(
    "remat", [None, *(pytest.param(p, marks=pytest.mark.slow) for p in bench.REMAT_POLICIES)]
)
def test_library_variant_step_is_the_trainer_step(walker_dims_batch, remat):
    """The packed gather, recomputed activations or not, takes the trainer's step."""
    trainer, state, data, _ = walker_dims_batch
    want_state, want = jax.jit(trainer.step)(state, jax.random.PRNGKey(5), data)
    step = bench.variant_step(trainer, concatenated=False, packed=True, remat=remat)
    got_state, got = step(state, jax.random.PRNGKey(5), data, bench.pack(data))
    np.testing.assert_allclose(got["loss"], want["loss"], rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(got_state), jax.tree_util.tree_leaves(want_state), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
