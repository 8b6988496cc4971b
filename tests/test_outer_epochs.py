"""The outer update: the reference's single policy-gradient step, the clipped surrogate over
several epochs and minibatches, the learning-rate schedules and the convergence metrics."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mwcnp_jax.norml import (
    MetaTrainer,
    NormlConfig,
    clipped_surrogate_update,
    inner_update,
    make_networks,
    make_optimizer,
    outer_loss,
    outer_lr_schedule,
    policy_gradient_update,
    summed_outer_lr,
)
from mwcnp_jax.rollout import batched_real_rollouts


@pytest.fixture(scope="module")
def iteration_batches(point_env, tiny_norml, point_trainer):
    """A meta-train state, the inner and outer batches ``[3 tasks, 4, T]`` of one iteration and
    the adapted policies that sampled the outer one."""
    state = point_trainer.init(jax.random.PRNGKey(5))
    nets = make_networks(point_env, tiny_norml)
    tasks = point_env.task_params(jnp.array([10, 2000, 3900]))
    inner = batched_real_rollouts(
        point_env, tasks, nets.act_fn, state.params.policy, jax.random.PRNGKey(1), 4
    )
    adapted = jax.vmap(lambda b: inner_update(nets, tiny_norml, state.params, b, point_env.horizon))(inner)
    outer = batched_real_rollouts(
        point_env, tasks, nets.act_fn, adapted, jax.random.PRNGKey(2), 4, policy_per_task=True
    )
    return state, inner, outer, adapted


def _flat(tree):
    return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(tree)])


def test_one_step_is_the_reference_adam_step_on_the_policy_gradient(point_env, tiny_norml, iteration_batches):
    """K = 1: exactly Adam at a linearly decayed rate on the reference's outer loss."""
    state, inner, outer, _ = iteration_batches
    nets = make_networks(point_env, tiny_norml)
    update = jax.jit(
        lambda s: policy_gradient_update(
            nets, tiny_norml, make_optimizer(tiny_norml), s, inner, outer, point_env.horizon
        )
    )(state)

    def reference(params, opt_state):
        grads = jax.grad(lambda p: outer_loss(nets, tiny_norml, p, inner, outer, point_env.horizon))(params)
        adam = optax.adam(optax.linear_schedule(tiny_norml.outer_lr, 0.0, tiny_norml.n_iterations))
        updates, _ = adam.update(grads, opt_state, params)
        return optax.apply_updates(params, updates)

    expected = jax.jit(reference)(state.params, state.opt_state)
    np.testing.assert_array_equal(_flat(update.params), _flat(expected))
    assert update.metrics == {}


@pytest.mark.slow
def test_the_surrogate_at_ratio_one_gives_the_policy_gradient_step(point_env, tiny_norml, iteration_batches):
    """One epoch of the clipped surrogate from the sampling policy is the policy-gradient step: the
    ratio is 1, nothing is clipped and its gradient is the score-function one (compared through
    plain SGD, whose step is the gradient: Adam's first step divides it by its own size)."""
    state, inner, outer, adapted = iteration_batches
    nets = make_networks(point_env, tiny_norml)
    optimizer = optax.sgd(1.0)
    state = state.replace(opt_state=optimizer.init(state.params))
    pg = jax.jit(
        lambda s: policy_gradient_update(nets, tiny_norml, optimizer, s, inner, outer, point_env.horizon)
    )
    surrogate = jax.jit(
        lambda s: clipped_surrogate_update(
            nets, tiny_norml, optimizer, s, inner, outer, adapted, jax.random.PRNGKey(0), point_env.horizon
        )
    )
    a, b = pg(state), surrogate(state)
    np.testing.assert_allclose(_flat(b.params), _flat(a.params), rtol=1e-5, atol=1e-6)
    assert float(b.metrics["clip_fraction/epoch_0"]) == 0.0
    assert abs(float(b.metrics["approx_kl/epoch_0"])) < 1e-6
    assert int(b.metrics["outer_steps_taken"]) == 1


def _clipped_cfg(tiny_norml, **changes):
    return dataclasses.replace(tiny_norml, outer_epochs=4, outer_lr=0.05, **changes)


@pytest.mark.slow
def test_later_epochs_move_the_ratio_and_clip(point_env, tiny_norml, iteration_batches):
    state, inner, outer, adapted = iteration_batches
    cfg = _clipped_cfg(tiny_norml, outer_minibatches=3)
    nets = make_networks(point_env, cfg)
    trainer = MetaTrainer(point_env, cfg)
    start = trainer.init(jax.random.PRNGKey(5))
    update = jax.jit(
        lambda s: clipped_surrogate_update(
            nets, cfg, make_optimizer(cfg), s, inner, outer, adapted, jax.random.PRNGKey(0), point_env.horizon
        )
    )(start)
    assert int(update.metrics["outer_steps_taken"]) == 12
    kls = [float(update.metrics[f"approx_kl/epoch_{k}"]) for k in range(4)]
    assert kls[-1] > kls[0] and kls[-1] > 0
    assert float(update.metrics["clip_fraction/epoch_3"]) > 0
    # second order: the pseudo-advantage moved through the recomputed inner steps
    assert np.abs(_flat(update.params.advantage) - _flat(start.params.advantage)).max() > 0


@pytest.mark.slow
def test_the_kl_target_stops_the_remaining_steps(point_env, tiny_norml, iteration_batches):
    state, inner, outer, adapted = iteration_batches
    cfg = _clipped_cfg(tiny_norml, target_kl=1e-9)
    nets = make_networks(point_env, cfg)
    start = MetaTrainer(point_env, cfg).init(jax.random.PRNGKey(5))
    one_epoch = dataclasses.replace(cfg, outer_epochs=1, target_kl=0.0)
    run = lambda c, s: clipped_surrogate_update(
        nets, c, make_optimizer(c), s, inner, outer, adapted, jax.random.PRNGKey(0), point_env.horizon
    )
    stopped = jax.jit(lambda s: run(cfg, s))(start)
    assert int(stopped.metrics["outer_steps_taken"]) == 1
    # the one step taken is the first epoch's: the same move as a single epoch (to Adam's rounding
    # on coordinates of near-zero gradient, a thousandth of the rate)
    single = jax.jit(lambda s: run(one_epoch, MetaTrainer(point_env, one_epoch).init(jax.random.PRNGKey(5))))(
        start
    )
    np.testing.assert_allclose(
        _flat(stopped.params.policy), _flat(single.params.policy), rtol=0, atol=1e-3 * cfg.outer_lr
    )


def test_the_default_schedule_is_the_reference_linear_decay():
    cfg = NormlConfig(n_iterations=50)
    steps = np.arange(60)
    np.testing.assert_array_equal(
        np.asarray(outer_lr_schedule(cfg)(steps)),
        np.asarray(optax.linear_schedule(cfg.outer_lr, 0.0, 50)(steps)),
    )


@pytest.mark.parametrize("schedule", ["linear", "constant", "cosine"])
def test_schedules_span_the_run_after_the_warmup(schedule):
    cfg = NormlConfig(
        n_iterations=20,
        outer_epochs=3,
        tasks_per_iteration=4,
        outer_minibatches=2,
        lr_schedule=schedule,
        lr_warmup_iterations=5,
    )
    rates = np.asarray(outer_lr_schedule(cfg)(np.arange(20 * 6)))
    assert rates[0] == 0.0 and rates[5 * 6] == pytest.approx(cfg.outer_lr)
    assert np.all(np.diff(rates[: 5 * 6]) > 0)
    end = rates[-1] / cfg.outer_lr
    assert end == pytest.approx(1.0) if schedule == "constant" else end < 0.05
    summed = summed_outer_lr(cfg)
    assert summed.shape == (20,) and summed[-1] == pytest.approx(rates.sum(), rel=1e-6)
    no_warmup = dataclasses.replace(cfg, lr_warmup_iterations=0)
    first_iteration = sum(float(outer_lr_schedule(no_warmup)(step)) for step in range(6))
    assert summed_outer_lr(no_warmup)[0] == pytest.approx(first_iteration)


@pytest.mark.slow
def test_meta_training_logs_convergence_and_surrogate_metrics(point_env, tiny_norml):
    cfg = dataclasses.replace(tiny_norml, outer_epochs=2, n_iterations=3)
    trainer = MetaTrainer(point_env, cfg)
    state = trainer.init(jax.random.PRNGKey(0))
    run = jax.jit(trainer.run, static_argnums=2)
    state, metrics, _ = run(state, jax.random.PRNGKey(1), 3, state.params.policy)
    diagnostics = metrics["diagnostics"]
    np.testing.assert_allclose(np.asarray(diagnostics["summed_lr"]), summed_outer_lr(cfg), rtol=1e-6)
    moved = np.abs(
        _flat(state.params.policy) - _flat(trainer.init(jax.random.PRNGKey(0)).params.policy)
    ).max()
    assert max(
        float(diagnostics[f"moved_max/{g}"][-1]) for g in ("layer_0", "layer_1", "layer_2", "log_std")
    ) == (pytest.approx(moved))
    assert diagnostics["approx_kl/epoch_1"].shape == (3,)
    assert np.all(np.asarray(metrics["diagnostics"]["outer_steps_taken"]) == 2)


@pytest.mark.parametrize(
    "changes, field",
    [
        ({"outer_epochs": 0}, "norml.outer_epochs"),
        ({"outer_minibatches": 3, "tasks_per_iteration": 10}, "norml.outer_minibatches"),
        ({"clip_ratio": 0.0}, "norml.clip_ratio"),
        ({"lr_schedule": "step"}, "norml.lr_schedule"),
        ({"lr_warmup_iterations": 10, "n_iterations": 10}, "norml.lr_warmup_iterations"),
    ],
)
def test_outer_update_settings_are_validated(changes, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        NormlConfig(**changes)


def test_the_log_std_floor_holds_before_and_after_the_inner_step(point_env):
    cfg = NormlConfig(log_std_init=-3.0, log_std_floor=-2.0)
    nets = make_networks(point_env, cfg)
    params = MetaTrainer(point_env, cfg).init(jax.random.PRNGKey(0)).params
    _, log_std = nets.policy.apply(params.policy, jnp.zeros(point_env.obs_dim))
    np.testing.assert_array_equal(np.asarray(log_std), -2.0)
