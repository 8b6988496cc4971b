import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwcnp_jax.norml import (
    REFERENCE_CONFIGS,
    MetaTrainer,
    NormlConfig,
    baseline_features,
    discounted_returns,
    inner_update,
    linear_baseline,
    make_networks,
    make_optimizer,
    outer_loss,
)
from mwcnp_jax.rollout import batched_real_rollouts


@pytest.fixture(scope="module")
def batches(point_env, tiny_norml, point_trainer):
    """Fixed inner and outer batches [tasks, rollouts, T] for gradient checks."""
    state = point_trainer.init(jax.random.PRNGKey(5))
    nets = make_networks(point_env, tiny_norml)
    params = point_env.task_params(jnp.array([10, 2000, 3900]))
    inner = batched_real_rollouts(
        point_env, params, nets.act_fn, state.params.policy, jax.random.PRNGKey(1), 4
    )
    outer = batched_real_rollouts(
        point_env, params, nets.act_fn, state.params.policy, jax.random.PRNGKey(2), 4
    )
    return state.params, inner, outer


def _to64(tree):
    return jax.tree_util.tree_map(
        lambda x: jnp.asarray(x, jnp.float64) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree
    )


def test_advantage_gradient_is_second_order_and_matches_finite_differences(point_env, tiny_norml, batches):
    nets = make_networks(point_env, tiny_norml)
    with jax.enable_x64(True):
        params, inner, outer = _to64(batches)
        # jitted whole: run op by op, the second-order gradient compiles hundreds of small programs
        loss = jax.jit(lambda p: outer_loss(nets, tiny_norml, p, inner, outer, point_env.horizon))
        grads = jax.jit(jax.grad(loss))(params)
        flat_grad = jnp.concatenate([g.ravel() for g in jax.tree_util.tree_leaves(grads.advantage)])
        assert float(jnp.linalg.norm(flat_grad)) > 1e-6
        direction = jax.tree_util.tree_map(
            lambda x: jax.random.normal(jax.random.PRNGKey(x.size), x.shape, x.dtype), params.advantage
        )
        analytic = sum(
            jnp.vdot(g, d)
            for g, d in zip(
                jax.tree_util.tree_leaves(grads.advantage), jax.tree_util.tree_leaves(direction), strict=True
            )
        )
        eps = 1e-5
        shifted = lambda s: params.replace(
            advantage=jax.tree_util.tree_map(lambda p, d: p + s * d, params.advantage, direction)
        )
        numeric = (loss(shifted(eps)) - loss(shifted(-eps))) / (2 * eps)
        np.testing.assert_allclose(float(analytic), float(numeric), rtol=1e-4, atol=1e-9)


def test_learned_inner_lr_and_offset_receive_gradients(point_env, batches):
    cfg = dataclasses.replace(REFERENCE_CONFIGS["cartpole_norml"], inner_lr=0.1)
    nets = make_networks(point_env, cfg)
    trainer = MetaTrainer(point_env, cfg)
    params = trainer.init(jax.random.PRNGKey(0)).params
    _, inner, outer = batches
    grads = jax.jit(jax.grad(lambda p: outer_loss(nets, cfg, p, inner, outer, point_env.horizon)))(params)
    norm = lambda tree: float(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(tree)))
    assert norm(grads.inner_lr) > 0 and norm(grads.offset) > 0 and norm(grads.advantage) > 0


def test_discounted_returns_match_a_loop():
    rewards = jnp.array([[1.0, 2.0, 3.0, 4.0]])
    mask = jnp.array([[True, True, True, False]])
    got = discounted_returns(rewards, mask, 0.5)
    np.testing.assert_allclose(got, [[1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3, 0]], rtol=1e-6)


def test_linear_baseline_fits_a_linear_function_of_its_features():
    obs = jax.random.normal(jax.random.PRNGKey(0), (6, 10, 2))
    returns = 3.0 * obs[..., 0] - obs[..., 1] + 0.5
    mask = jnp.ones((6, 10), bool)
    time = jnp.broadcast_to(jnp.arange(10), (6, 10))
    fitted = jax.jit(linear_baseline, static_argnums=4)(obs, time, returns, mask, 10, 1e-5)
    np.testing.assert_allclose(fitted, returns, atol=1e-3)


def test_linear_baseline_fits_when_an_observation_component_is_constant():
    """The reference cart-pole's hidden velocities are -1 at every step: their features duplicate
    the intercept. The float32 fit must still match the float64 ridge solution."""
    key_obs, key_noise = jax.random.split(jax.random.PRNGKey(0))
    obs = (
        jax.random.uniform(key_obs, (25, 500, 4), minval=-0.5, maxval=0.5)
        .at[..., 1]
        .set(-1.0)
        .at[..., 3]
        .set(-1.0)
    )
    time = jnp.broadcast_to(jnp.arange(500), (25, 500))
    returns = 20.0 + 5.0 * obs[..., 0] - 3.0 * obs[..., 2] ** 2 + jax.random.normal(key_noise, (25, 500))
    mask = jnp.ones((25, 500), bool)
    got = np.asarray(jax.jit(linear_baseline, static_argnums=4)(obs, time, returns, mask, 500, 1e-5))
    x = np.asarray(jax.jit(baseline_features, static_argnums=2)(obs, time, 500), np.float64).reshape(-1, 16)
    y = np.asarray(returns, np.float64).reshape(-1)
    want = x @ np.linalg.solve(x.T @ x + 1e-5 * np.eye(16), x.T @ y)
    np.testing.assert_allclose(got.reshape(-1), want, atol=2e-2)
    assert abs(np.mean(y - got.reshape(-1))) < 1e-2  # not the fallback to 0


def _variant(name: str) -> NormlConfig:
    return dataclasses.replace(
        REFERENCE_CONFIGS[name], tasks_per_iteration=2, rollouts_per_task=3, n_iterations=5
    )


def _max_change(a, b) -> float:
    return max(
        float(jnp.max(jnp.abs(x - y)))
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    )


@pytest.mark.parametrize("name", ["point_norml", "cartpole_maml", "cartpole_dr"])
def test_each_variant_adapts_from_what_it_should(point_env, batches, name):
    """NoRML's step follows the learned advantage A_psi(s, a, s') and ignores rewards; MAML's
    follows the rewards' advantages and ignores psi; DR does not adapt at all."""
    cfg = _variant(name)
    nets = make_networks(point_env, cfg)
    params = dataclasses.replace(
        MetaTrainer(point_env, cfg).init(jax.random.PRNGKey(0)).params, policy=batches[0].policy
    )
    batch = jax.tree_util.tree_map(lambda x: x[0], batches[1])  # one task [R, T]
    adapt = jax.jit(lambda p, b: inner_update(nets, cfg, p, b, point_env.horizon))
    other_rewards = batch._replace(reward=batch.reward * -2.0 + 1.0)
    other_psi = params.replace(advantage=jax.tree_util.tree_map(lambda x: 1.5 * x + 0.1, params.advantage))
    adapted = adapt(params, batch)
    moved = _max_change(adapted, params.policy)
    by_rewards = _max_change(adapt(params, other_rewards), adapted)
    by_psi = _max_change(adapt(other_psi, batch), adapted)
    if cfg.variant == "dr":
        assert moved == by_rewards == by_psi == 0.0
    elif cfg.variant == "maml":
        assert moved > 1e-6 and by_rewards > 1e-6 and by_psi == 0.0
    else:
        assert moved > 1e-6 and by_psi > 1e-6 and by_rewards == 0.0


def test_dr_trains_the_policy_alone(point_env, batches):
    """Domain randomisation: the outer gradient is the policy gradient at theta; nothing reaches
    A_psi, the inner learning rate or the offset."""
    cfg = _variant("cartpole_dr")
    nets = make_networks(point_env, cfg)
    params = dataclasses.replace(
        MetaTrainer(point_env, cfg).init(jax.random.PRNGKey(0)).params, policy=batches[0].policy
    )
    _, inner, outer = batches
    grads = jax.jit(jax.grad(lambda p: outer_loss(nets, cfg, p, inner, outer, point_env.horizon)))(params)
    norm = lambda tree: float(sum(jnp.sum(g**2) for g in jax.tree_util.tree_leaves(tree)))
    assert norm(grads.policy) > 0
    assert norm(grads.advantage) == norm(grads.inner_lr) == norm(grads.offset) == 0.0


@pytest.mark.slow
def test_maml_step_learns_the_inner_rate_and_leaves_psi(point_env):
    """One whole MAML meta-iteration (learned per-parameter inner rates, no offset): the rates
    and theta move; A_psi, which MAML never reads, keeps its initial values."""
    trainer = MetaTrainer(point_env, _variant("cartpole_maml"))
    before = trainer.init(jax.random.PRNGKey(0))
    state, metrics, log = jax.jit(trainer.step)(before, jax.random.PRNGKey(1))
    assert int(state.iteration) == 1 and not bool(metrics["update_skipped"])
    assert log.obs.shape == (2, 6, point_env.horizon, 2)
    assert _max_change(state.params.inner_lr, before.params.inner_lr) > 0
    assert _max_change(state.params.policy, before.params.policy) > 0
    assert _max_change(state.params.advantage, before.params.advantage) == 0.0


def test_meta_training_improves_post_update_return(trained_state):
    _, metrics, _ = trained_state
    post = np.asarray(metrics["post_update_return"])
    assert post[-5:].mean() > post[:5].mean() + 1.0


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="tasks_per_iteration must be positive"):
        NormlConfig(tasks_per_iteration=0)
    with pytest.raises(ValueError, match="unknown NoRML variant"):
        NormlConfig(variant="ppo")
    with pytest.raises(ValueError, match="offset_lr_scale must be positive"):
        NormlConfig(offset_lr_scale=0.0)
    with pytest.raises(ValueError, match="log_dtype must be float32 or float16"):
        NormlConfig(log_dtype="bfloat16")
    with pytest.raises(ValueError, match="log_every_iterations must be positive"):
        NormlConfig(log_every_iterations=0)


def test_offset_lr_scale_scales_only_the_offsets_steps(batches):
    params, _, _ = batches
    grads = jax.tree_util.tree_map(lambda x: jnp.full_like(x, 0.3), params)
    steps = {}
    for scale in (1.0, 0.1):
        optimizer = make_optimizer(NormlConfig(offset_lr_scale=scale, max_grad_norm=1.0))
        steps[scale], _ = jax.jit(optimizer.update)(grads, optimizer.init(params), params)
    for name in ("policy", "advantage", "inner_lr", "offset"):
        want = 0.1 if name == "offset" else 1.0
        for full, scaled in zip(
            jax.tree_util.tree_leaves(getattr(steps[1.0], name)),
            jax.tree_util.tree_leaves(getattr(steps[0.1], name)),
            strict=True,
        ):
            assert float(jnp.abs(full).max()) > 0
            np.testing.assert_allclose(scaled, want * full, rtol=1e-6, err_msg=name)
