"""The reference NoRML configs do what their names say, and run by name from the command line."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cartpole, point
from experiments.cli import parse_config
from mwcnp_jax.adapt import EvalConfig, Evaluator
from mwcnp_jax.cnp import CNP, CNPConfig, Normalizer
from mwcnp_jax.norml import (
    ALGORITHM_FIELDS,
    REFERENCE_CONFIGS,
    MetaTrainer,
    inner_step,
    inner_update,
    make_networks,
    real_advantages,
)
from mwcnp_jax.rollout import batched_real_rollouts

tree_map = jax.tree_util.tree_map
leaves = jax.tree_util.tree_leaves

# What the names promise: (variant, offset, learned per-parameter inner rates)
PROMISED = {
    "cartpole_dr": ("dr", False, False),
    "cartpole_maml": ("maml", False, True),
    "cartpole_maml_offset": ("maml", True, True),
    "cartpole_maml_laf": ("norml", False, True),
    "cartpole_norml": ("norml", True, True),
    "point_maml": ("maml", False, True),
    "point_maml_offset": ("maml", True, True),
    "point_maml_laf": ("norml", False, False),
    "point_norml": ("norml", True, False),
}


def test_every_reference_config_is_the_algorithm_its_name_says():
    assert set(REFERENCE_CONFIGS) == set(PROMISED)
    for name, (variant, offset, learned) in PROMISED.items():
        cfg = REFERENCE_CONFIGS[name]
        assert (cfg.variant, cfg.use_offset, cfg.learn_inner_lr) == (variant, offset, learned), name
        assert cfg.gamma == (0.97 if name.startswith("cartpole") else 0.9), name


@pytest.fixture(scope="module")
def one_task(point_env):
    """A point-task batch ``[R, T]`` of a fresh policy, and meta params with a non-zero offset."""
    cfg = REFERENCE_CONFIGS["point_norml"]
    params = jax.jit(MetaTrainer(point_env, cfg).init)(jax.random.PRNGKey(0)).params
    params = params.replace(offset=tree_map(lambda x: jnp.full_like(x, 0.01), params.offset))
    nets = make_networks(point_env, cfg)
    rollouts = jax.jit(
        lambda task, policy, key: batched_real_rollouts(point_env, task, nets.act_fn, policy, key, 6)
    )
    batch = rollouts(point_env.task_params(jnp.array([1234])), params.policy, jax.random.PRNGKey(1))
    return params, tree_map(lambda x: x[0], batch)


def _adapt(env, name, params, batch, **changes):
    cfg = dataclasses.replace(REFERENCE_CONFIGS[name], **changes)
    nets = make_networks(env, cfg)
    return jax.jit(lambda p, b: inner_update(nets, cfg, p, b, env.horizon))(params, batch), cfg


def test_dr_takes_no_inner_step(point_env, one_task):
    params, batch = one_task
    # even with a non-zero offset in the params, a rate and the offset switched on
    adapted, _ = _adapt(
        point_env,
        "cartpole_dr",
        params.replace(inner_lr=jnp.asarray(1.0)),
        batch,
        use_offset=True,
        inner_lr=1.0,
    )
    for post, pre in zip(leaves(adapted), leaves(params.policy), strict=True):
        np.testing.assert_array_equal(post, pre)


def test_maml_steps_on_the_real_advantage_and_norml_never_reads_rewards(point_env, one_task):
    params, batch = one_task
    scaled = batch._replace(reward=3.0 * batch.reward)
    for name in ("cartpole_maml", "point_norml"):
        cfg = REFERENCE_CONFIGS[name]
        nets = make_networks(point_env, cfg)
        lr = (
            jnp.asarray(0.05)
            if not cfg.learn_inner_lr
            else tree_map(lambda p: jnp.full_like(p, 0.05), params.policy)
        )
        step = jax.jit(functools.partial(inner_step, nets, cfg), static_argnums=2)
        parts, parts_scaled = (
            step(params.replace(inner_lr=lr), batch, point_env.horizon),
            step(params.replace(inner_lr=lr), scaled, point_env.horizon),
        )
        if cfg.variant == "maml":
            np.testing.assert_allclose(
                parts.weights,
                jax.jit(real_advantages, static_argnums=(1, 2))(batch, cfg, point_env.horizon),
                rtol=1e-6,
            )
            # the advantage, and with it the step, is linear in the rewards
            for a, b in zip(leaves(parts_scaled.step), leaves(parts.step), strict=True):
                np.testing.assert_allclose(a, 3.0 * b, rtol=1e-3, atol=1e-7)
            assert max(float(jnp.abs(s).max()) for s in leaves(parts.step)) > 0
        else:
            for a, b in zip(leaves(parts_scaled.step), leaves(parts.step), strict=True):
                np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", ["cartpole_maml_offset", "cartpole_norml"])
def test_the_offset_switch_adds_exactly_e(point_env, one_task, name):
    params, batch = one_task
    lr = tree_map(lambda p: jnp.full_like(p, 1e-3), params.policy)
    params = params.replace(inner_lr=lr)
    with_offset, _ = _adapt(point_env, name, params, batch)
    without, _ = _adapt(point_env, name, params, batch, use_offset=False)
    for a, b, e in zip(leaves(with_offset), leaves(without), leaves(params.offset), strict=True):
        np.testing.assert_allclose(a - b, e, rtol=1e-5, atol=1e-7)


def test_norml_config_by_name_keeps_the_presets_sizes_and_lets_flags_override():
    cfg = parse_config(
        cartpole.PRESETS,
        ["--preset", "quick", "--norml-config", "cartpole_maml_laf", "--norml.outer-lr", "1e-3"],
        prog="cartpole",
    )
    reference = REFERENCE_CONFIGS["cartpole_maml_laf"]
    quick = cartpole.PRESETS["quick"].norml
    assert cfg.norml_config == "cartpole_maml_laf"
    assert (cfg.norml.variant, cfg.norml.use_offset, cfg.norml.inner_lr) == ("norml", False, 1e-5)
    assert cfg.norml.outer_lr == 1e-3  # the flag wins over the named config
    assert cfg.norml.log_std_init == reference.log_std_init
    assert (cfg.norml.n_iterations, cfg.norml.rollouts_per_task, cfg.norml.log_rollouts_per_phase) == (
        quick.n_iterations,
        quick.rollouts_per_task,
        quick.log_rollouts_per_phase,
    )
    assert all(getattr(cfg.norml, f) == getattr(reference, f) for f in ALGORITHM_FIELDS if f != "outer_lr")
    assert parse_config(cartpole.PRESETS, [], prog="cartpole").norml_config is None


@pytest.mark.parametrize(
    "presets, name, message",
    [
        (cartpole.PRESETS, "cartpole_ppo", "unknown NoRML config 'cartpole_ppo' for cartpole; choose one of"),
        (point.PRESETS, "cartpole_norml", "unknown NoRML config 'cartpole_norml' for point"),
    ],
)
def test_unknown_norml_config_is_one_line_usage_error(capsys, presets, name, message):
    with pytest.raises(SystemExit) as exit_:
        parse_config(presets, ["--norml-config", name], prog="x")
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


@pytest.mark.slow
def test_imagined_rollouts_as_long_as_the_real_data(point_env):
    cfg = REFERENCE_CONFIGS["point_norml"]
    params = jax.jit(MetaTrainer(point_env, cfg).init)(jax.random.PRNGKey(0)).params
    cnp = CNP(2, 2, CNPConfig(encoder_hidden=(8,), latent_dim=4, decoder_hidden=(8,)))
    model = cnp.init(jax.random.PRNGKey(0), Normalizer.identity(2, 2))
    task = tree_map(lambda x: x[0], point_env.task_params(jnp.array([500])))

    def imagined(length):
        evaluator = Evaluator(
            point_env, cfg, cnp, EvalConfig(n_adaptation_rollouts=6, imagination_length=length)
        )
        _, one_real, rollouts, _ = jax.jit(evaluator.adaptation_rollouts, static_argnums=4)(
            params, model, task, jax.random.PRNGKey(2), 3
        )
        assert int(one_real.mask.sum()) == 3
        return np.asarray(rollouts.mask)

    full, cut = imagined("horizon"), imagined("context")
    assert full.sum(-1).max() > 3  # the default runs on past the real data (the untrained CNP's
    # termination head ends some rollouts early)
    np.testing.assert_array_equal(cut, full & (np.arange(point_env.horizon) < 3))


def test_imagination_length_is_validated():
    with pytest.raises(ValueError, match="eval.imagination_length must be one of horizon, context"):
        EvalConfig(imagination_length="tuples")
