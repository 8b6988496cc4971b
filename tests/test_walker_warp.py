"""The Walker on MJX's Warp implementation (``WalkerEnv(backend="warp")``, MuJoCo Warp).

Skipped where warp-lang is not installed (it is an optional extra; Warp runs on NVIDIA GPUs and,
slowly, on the CPU). Nested ``vmap`` (tasks x rollouts, as the pipeline batches) of 8 tasks
(4 sampled, 4 corners) x 2 rollouts, 20 env steps of random actions, native MuJoCo's converged
solver on both: every world within ``CONVERGED_TOL`` of the native backend, and the tasks'
dynamics differ (each world reads its own task's model, not ``world % tasks``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from walker_helpers import CONVERGED_SOLVER, CONVERGED_TOL, TINY_NORML, sampled_and_corner_tasks, scan_rollout

from mwcnp_jax.envs.walker import WalkerEnv
from mwcnp_jax.norml import MetaTrainer

warp_installed = pytest.importorskip("mujoco.mjx.warp").WARP_INSTALLED
pytestmark = pytest.mark.skipif(not warp_installed, reason="warp-lang is not installed")

ROLLOUTS = 2


def nested_rollouts(env, params, state, actions):
    """``vmap`` over tasks of ``vmap`` over rollouts (params shared) -> (qpos, qvel) [n, R, T, 9]."""

    def one(state, params, actions):
        result = scan_rollout(env, state, params, actions)
        return result.state.qpos, result.state.qvel

    inner = jax.vmap(one, in_axes=(0, None, 0))
    return jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(inner))(state, params, actions))


def test_warp_matches_native_under_nested_vmap():
    native = WalkerEnv(**CONVERGED_SOLVER, backend="mujoco")
    warp = WalkerEnv(**CONVERGED_SOLVER, backend="warp")
    assert warp.resolved_backend == "warp"
    params, state, _, actions = sampled_and_corner_tasks(native)
    # Two rollouts per task: the second starts from another task's initial state and actions.
    state = jax.tree_util.tree_map(lambda x: jnp.stack([x, jnp.roll(x, 1, axis=0)], 1), state)
    actions = jnp.stack([actions, jnp.roll(actions, 1, axis=0)], 1)
    want = nested_rollouts(native, params, state, actions)
    got = nested_rollouts(warp, params, state, actions)
    for name, w, g in zip(("qpos", "qvel"), want, got, strict=True):
        assert np.isfinite(g).all()
        error = np.abs(g - w).max()
        assert error < CONVERGED_TOL[name], (name, error)
    # The tasks differ from each other by far more than the tolerance.
    assert np.abs(got[0][0, 0] - got[0][1, 0]).max() > 100 * CONVERGED_TOL["qpos"]


def test_meta_trainer_step_on_warp_matches_mjx():
    """The whole NoRML meta-iteration (2 seeds vmapped, both phases, the second-order outer
    gradient) runs on Warp and, with the converged solver on both engines, gives MJX-JAX's
    pre- and post-update returns from the same keys."""
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    returns = {}
    for backend in ("mjx", "warp"):
        trainer = MetaTrainer(WalkerEnv(**CONVERGED_SOLVER, backend=backend, horizon=10), TINY_NORML)
        step = jax.jit(jax.vmap(lambda s, k, t=trainer: t.step(s, k)[:2]))
        state, metrics = step(jax.vmap(trainer.init)(keys), keys)
        assert (np.asarray(state.iteration) == 1).all() and not np.asarray(metrics["update_skipped"]).any()
        assert np.isfinite(np.asarray(metrics["outer_loss"])).all()
        returns[backend] = np.stack(
            [np.asarray(metrics[k]) for k in ("pre_update_return", "post_update_return")]
        )
    np.testing.assert_allclose(returns["warp"], returns["mjx"], rtol=1e-3, atol=1e-3)
