"""The meta-training diagnostics and the test-time DATA / OFFSET split of the inner step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mwcnp_jax.adapt import EvalConfig, Evaluator
from mwcnp_jax.cnp import CNP, CNPConfig, Normalizer
from mwcnp_jax.diagnostics import cosine, meta_diagnostics
from mwcnp_jax.norml import InnerStep, apply_inner_step
from mwcnp_jax.pipeline import diagnostics_rows
from mwcnp_jax.rollout import Transition

tree_map = jax.tree_util.tree_map


def _policy(value):
    """A policy-shaped tree (two Dense layers and a log-std) filled from ``value(shape)``."""
    dense = lambda i, n: {"kernel": value((n, n)), "bias": value((n,))}
    return {"params": {"MLP_0": {"Dense_0": dense(0, 3), "Dense_1": dense(1, 2)}, "log_std": value((2,))}}


def _batch(actions, mask):
    """A batch ``[tasks, R, T]`` with the given actions ``[tasks, R, T, 2]`` and mask."""
    shape = mask.shape
    zeros = jnp.zeros((*shape, 1))
    time = jnp.broadcast_to(jnp.arange(shape[-1], dtype=jnp.int32), shape)
    return Transition(zeros, actions, jnp.zeros(shape), zeros, jnp.zeros(shape, bool), mask, time)


@pytest.fixture(scope="module")
def constructed():
    """theta_0, theta and an offset whose cosine with theta - theta_0 is +1 (layer 0), 0 (layer 1)
    and -1 (log-std); fixed inner rate -0.5; two tasks with steps of 1 and 2 everywhere."""
    keys = iter(jax.random.split(jax.random.PRNGKey(0), 16))
    theta0 = _policy(lambda shape: jax.random.normal(next(keys), shape))
    d0 = {"kernel": jax.random.normal(next(keys), (3, 3)), "bias": jax.random.normal(next(keys), (3,))}
    m = jax.random.normal(next(keys), (2,))
    moved = {
        "params": {
            "MLP_0": {"Dense_0": d0, "Dense_1": {"kernel": jnp.zeros((2, 2)), "bias": jnp.array([1.0, 2.0])}},
            "log_std": m,
        }
    }
    offset = {
        "params": {
            "MLP_0": {
                "Dense_0": tree_map(lambda d: 3.0 * d, d0),
                "Dense_1": {"kernel": jnp.zeros((2, 2)), "bias": jnp.array([2.0, -1.0])},
            },
            "log_std": -0.5 * m,
        }
    }
    theta = tree_map(jnp.add, theta0, moved)
    n_tasks = 2
    per_task = lambda tree: tree_map(lambda x: jnp.broadcast_to(x, (n_tasks, *x.shape)), tree)
    step = tree_map(lambda x: jnp.stack([jnp.full_like(x, 1.0), jnp.full_like(x, 2.0)]), theta)
    mask = jnp.array([[[True, True, False, False]], [[True, True, True, True]]])  # 2 and 4 valid
    actions = jnp.array([0.5, 1.5, -3.0, 9.0])[None, None, :, None] * jnp.ones((n_tasks, 1, 4, 2))
    # valid components beyond 1: task 0 one step of 2 (x2 dims), task 1 three of 4 -> (2+6)/12
    weights = jnp.array([[[1.0, 3.0, 99.0, 99.0]], [[0.0, 0.0, 2.0, 2.0]]])  # stds 1 and 1
    parts = InnerStep(step, per_task(offset), weights)
    adapted = jax.vmap(apply_inner_step, in_axes=(None, 0))(theta, parts)
    batch = _batch(actions, mask)
    out = meta_diagnostics(theta, jnp.asarray(-0.5), theta0, parts, adapted, batch, batch, 1.0)
    return out, theta, offset, step


def test_offset_cosine_with_the_meta_update_on_a_constructed_state(constructed):
    out = constructed[0]
    np.testing.assert_allclose(out["offset_cos_meta_update/layer_0"], 1.0, rtol=1e-5)
    np.testing.assert_allclose(out["offset_cos_meta_update/log_std"], -1.0, rtol=1e-5)
    np.testing.assert_allclose(out["offset_cos_meta_update/layer_1"], 0.0, atol=1e-6)
    assert float(cosine(jnp.zeros(3), jnp.ones(3))) == 0.0  # undefined -> 0, not NaN


def test_norms_rates_counts_and_shares_on_a_constructed_state(constructed):
    out, theta, offset, _ = constructed
    # layer 0 has 3 x 3 + 3 = 12 parameters; steps are 1 (task 0) and 2 (task 1) everywhere
    np.testing.assert_allclose(out["step_norm/layer_0"], (np.sqrt(12) + 2 * np.sqrt(12)) / 2, rtol=1e-6)
    np.testing.assert_allclose(
        out["offset_norm/log_std"], np.linalg.norm(offset["params"]["log_std"]), rtol=1e-6
    )
    for group in ("layer_0", "layer_1", "log_std"):  # a fixed scalar rate counts everywhere
        assert float(out[f"inner_lr_mean/{group}"]) == float(out[f"inner_lr_max/{group}"]) == -0.5
        assert float(out[f"inner_lr_frac_negative/{group}"]) == 1.0
    np.testing.assert_allclose(out["log_std_pre"], np.mean(theta["params"]["log_std"]), rtol=1e-6)
    expected_post = np.mean(theta["params"]["log_std"] + offset["params"]["log_std"]) - 1.5
    np.testing.assert_allclose(out["log_std_post"], expected_post, rtol=1e-5)
    assert float(out["valid_transitions_inner"]) == 3.0  # (2 + 4) / 2 tasks
    np.testing.assert_allclose(out["inner_advantage_std"], 1.0, rtol=1e-6)  # masked steps ignored
    np.testing.assert_allclose(out["action_beyond_clip_inner"], 8 / 12, rtol=1e-6)
    assert all(0.0 <= float(out[k]) <= 1.0 for k in out if "frac" in k or "beyond_clip" in k)


def test_meta_step_logs_the_diagnostics_of_the_trained_state(trained_state, point_trainer):
    _, metrics, _ = trained_state  # 20 iterations, fixed inner rate 10, no initial policy given
    diagnostics = {k: np.asarray(v) for k, v in metrics["diagnostics"].items()}
    assert not any(k.startswith("offset_cos") for k in diagnostics)
    assert diagnostics["step_norm/layer_0"].shape == (20,)
    assert np.all(diagnostics["inner_lr_mean/layer_1"] == 10.0)
    assert np.all(diagnostics["valid_transitions_inner"] == 4 * point_trainer.env.horizon)
    # the offset starts at 0 and is learned: its norm grows
    assert diagnostics["offset_norm/layer_2"][0] == 0.0 < diagnostics["offset_norm/layer_2"][-1]
    for key in ("action_beyond_clip_inner", "action_beyond_clip_outer", "inner_lr_frac_negative/log_std"):
        assert np.all((diagnostics[key] >= 0) & (diagnostics[key] <= 1)), key


@pytest.mark.slow
def test_meta_step_with_an_initial_policy_reports_the_cosine(point_trainer):
    state = point_trainer.init(jax.random.PRNGKey(0))
    run = jax.jit(lambda s, k, p0: point_trainer.run(s, k, 2, p0))
    _, metrics, _ = run(state, jax.random.PRNGKey(1), state.params.policy)
    cos = np.asarray(metrics["diagnostics"]["offset_cos_meta_update/layer_0"])
    assert cos[0] == 0.0 and -1.0 <= cos[1] <= 1.0  # theta = theta_0 and e = 0 at the first step


def test_diagnostics_rows_pick_every_nth_iteration_and_the_last():
    metrics = {
        "pre_update_return": np.arange(2 * 20, dtype=np.float32).reshape(2, 20),
        "update_skipped": np.zeros((2, 20), bool),
    }
    rows = diagnostics_rows(metrics, (3, 4), first_iteration=20, every=10, last_iteration=39)
    assert [(r["iteration"], r["seed"]) for r in rows] == [
        (20, 3),
        (20, 4),
        (30, 3),
        (30, 4),
        (39, 3),
        (39, 4),
    ]
    assert rows[3]["pre_update_return"] == 30.0 and rows[3]["update_skipped"] is False


def test_data_and_offset_are_the_two_parts_of_norml_1(point_env, tiny_norml, trained_state):
    state = trained_state[0]
    cnp = CNP(2, 2, CNPConfig(encoder_hidden=(8,), latent_dim=4, decoder_hidden=(8,)))
    model = cnp.init(jax.random.PRNGKey(0), Normalizer.identity(2, 2))
    evaluator = Evaluator(point_env, tiny_norml, cnp, EvalConfig(n_adaptation_rollouts=3, n_seeds=1))
    task = tree_map(lambda x: x[0], point_env.task_params(jnp.array([500])))
    policies = jax.jit(evaluator.adapt)(state.params, model, task, jax.random.PRNGKey(3)).policies
    pick = policies.__getitem__
    theta = state.params.policy
    # NORML-1 = theta - alpha grad + e = DATA + OFFSET - theta, and OFFSET = theta + e
    combined = tree_map(lambda d, o, t: d + o - t, pick("DATA"), pick("OFFSET"), theta)
    for a, b in zip(
        jax.tree_util.tree_leaves(combined), jax.tree_util.tree_leaves(pick("NORML-1")), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for a, b, e in zip(
        *map(jax.tree_util.tree_leaves, (pick("OFFSET"), theta, state.params.offset)), strict=True
    ):
        np.testing.assert_allclose(a, b + e, rtol=1e-6)
    assert any(
        np.abs(np.asarray(d) - np.asarray(t)).max() > 0
        for d, t in zip(*map(jax.tree_util.tree_leaves, (pick("DATA"), theta)), strict=True)
    )
