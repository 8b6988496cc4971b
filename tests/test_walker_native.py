"""The native MuJoCo backend of the Walker (``WalkerEnv(backend="mujoco")``, envs/walker/native.py).

* against direct ``mujoco.mj_step`` on a model built by plain attribute writes: bit-identical when
  the reference rounds the state to float32 between env steps as the env's state does; within
  ``NATIVE_F64_TOL`` of an unrounded float64 run over the 20 steps;
* against the MJX backend over 20 env steps of 8 tasks (4 sampled, 4 corners): with native's
  converged solver within ``CONVERGED_TOL`` (the MJX parity bound of test_walker_env.py), with
  the fast default solver one step at a time from the same states within ``FAST_STEP_TOL`` (the
  two-iteration solver is unconverged, so float32 vs float64 shows);
* the pipeline runs unchanged: nested ``vmap`` (tasks x rollouts) of ``real_rollout`` under ``jit``
  is one host call per env step and equals the unbatched runs exactly; a jitted
  ``MetaTrainer.step`` runs on it;
* divergence guard, derived constants, the model cache, and the backend resolution.
"""

from __future__ import annotations

import operator
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco.mjx import warp as mjx_warp
from walker_helpers import (
    CONVERGED_SOLVER,
    CONVERGED_TOL,
    HORIZON,
    TINY_NORML,
    sampled_and_corner_tasks,
    scaled_model,
    scan_rollout,
    take,
)

from mwcnp_jax.envs.walker import WalkerEnv, load_mj_model
from mwcnp_jax.envs.walker import env as walker_env
from mwcnp_jax.envs.walker import native as walker_native
from mwcnp_jax.envs.walker.mjx_engine import MjxEngine
from mwcnp_jax.envs.walker.native import NativeEngine
from mwcnp_jax.norml import MetaTrainer
from mwcnp_jax.rollout import real_rollout

FAST_STEP_TOL = {"qpos": 0.05, "qvel": 5.0}  # worst of 160 steps; measured 1.0e-2 and 0.77
FAST_STEP_MEDIAN_TOL = {"qpos": 1e-5, "qvel": 1e-3}  # measured 2.4e-7 and 1.4e-5
NATIVE_F64_TOL = {"qpos": 1e-3, "qvel": 0.1}  # float32 rounding of the state, through 20 steps

NATIVE = WalkerEnv(backend="mujoco")
MJX = WalkerEnv(backend="mjx")


def batched_rollouts(env, params, state, actions):
    return jax.jit(jax.vmap(lambda s, p, a: scan_rollout(env, s, p, a)))(state, params, actions)


def mj_step_rollout(model, state, i, actions, frame_skip, round_f32):
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = state.qpos[i], state.qvel[i]
    data.qacc_warmstart[:] = state.qacc_warmstart[i]
    out = []
    for action in actions:
        data.ctrl[:] = action
        for _ in range(frame_skip):
            mujoco.mj_step(model, data)
        if round_f32:
            for field in (data.qpos, data.qvel, data.qacc_warmstart):
                field[:] = field.astype(np.float32)
        out.append(np.concatenate([data.qpos, data.qvel, data.qacc_warmstart]))
    return np.array(out)


@pytest.fixture(scope="module")
def tasks():
    params, state, _, actions = sampled_and_corner_tasks(NATIVE)
    return params, state, actions


@pytest.fixture(scope="module")
def native_fast(tasks):
    return batched_rollouts(NATIVE, *tasks)


def test_backend_resolution():
    assert WalkerEnv().backend == "auto"
    # auto is resolved at construction, by the rule tested on faked devices below.
    assert WalkerEnv().resolved_backend == walker_env.resolve_backend("auto")
    if jax.default_backend() == "cpu":
        assert WalkerEnv().resolved_backend == "mujoco"
    assert MJX.resolved_backend == "mjx" and NATIVE.resolved_backend == "mujoco"
    # The engine is picked once, at construction; equality and hashing ignore it.
    assert isinstance(MJX.engine, MjxEngine) and isinstance(NATIVE.engine, NativeEngine)
    assert WalkerEnv(backend="mjx") == MJX and hash(MJX) == hash(WalkerEnv(backend="mjx"))
    with pytest.raises(ValueError, match="backend"):
        WalkerEnv(backend="bullet")
    if not mjx_warp.WARP_INSTALLED:
        with pytest.raises(ValueError, match="warp-lang"):
            WalkerEnv(backend="warp")


@pytest.mark.parametrize(
    "platform, device_kind, warp_installed, expected",
    [
        ("cpu", "cpu", True, "mujoco"),
        ("gpu", "NVIDIA H100 80GB HBM3", True, "warp"),
        ("gpu", "NVIDIA H200", False, "mjx"),
        ("gpu", "AMD Instinct MI300X", True, "mjx"),  # Warp runs on NVIDIA GPUs only
    ],
)
def test_auto_picks_the_fastest_engine_of_the_device(
    monkeypatch, platform, device_kind, warp_installed, expected
):
    """``auto`` on a faked device: native MuJoCo on a CPU; on an NVIDIA GPU Warp where warp-lang
    is installed, else MJX-JAX (benchmarks/RESULTS.md 5b, 5e, 5f)."""

    device = types.SimpleNamespace(device_kind=device_kind)
    monkeypatch.setattr(walker_env.jax, "default_backend", lambda: platform)
    monkeypatch.setattr(walker_env.jax, "devices", lambda *_: [device])
    monkeypatch.setattr(walker_env.mjx_warp, "WARP_INSTALLED", warp_installed)
    assert walker_env.resolve_backend("auto") == expected
    assert walker_env.resolve_backend("mjx") == "mjx"  # a named engine is kept as it is


def test_matches_mj_step(tasks, native_fast):
    params, state, actions = tasks
    solver = dict(
        iterations=NATIVE.iterations, ls_iterations=NATIVE.ls_iterations, eulerdamp=NATIVE.eulerdamp
    )
    got = np.concatenate(
        [native_fast.state.qpos, native_fast.state.qvel, native_fast.state.qacc_warmstart], -1
    )
    for i in range(actions.shape[0]):
        model = scaled_model(take(params, i), **solver)
        exact = mj_step_rollout(model, state, i, np.asarray(actions[i]), NATIVE.frame_skip, True)
        np.testing.assert_array_equal(got[i, :, :18], exact[:, :18])
        np.testing.assert_allclose(got[i, :, 18:], exact[:, 18:], rtol=1e-6, atol=1e-5)
        f64 = mj_step_rollout(model, state, i, np.asarray(actions[i]), NATIVE.frame_skip, False)
        np.testing.assert_allclose(got[i, :, :9], f64[:, :9], rtol=0, atol=NATIVE_F64_TOL["qpos"])
        np.testing.assert_allclose(got[i, :, 9:18], f64[:, 9:18], rtol=0, atol=NATIVE_F64_TOL["qvel"])


@pytest.mark.slow  # a second MJX compile
def test_converged_solver_matches_mjx(tasks):
    native = batched_rollouts(WalkerEnv(backend="mujoco", **CONVERGED_SOLVER), *tasks)
    mjx = batched_rollouts(WalkerEnv(backend="mjx", **CONVERGED_SOLVER), *tasks)
    np.testing.assert_allclose(native.state.qpos, mjx.state.qpos, rtol=0, atol=CONVERGED_TOL["qpos"])
    np.testing.assert_allclose(native.state.qvel, mjx.state.qvel, rtol=0, atol=CONVERGED_TOL["qvel"])
    np.testing.assert_allclose(native.reward, mjx.reward, rtol=0, atol=CONVERGED_TOL["qpos"] / NATIVE.dt)
    np.testing.assert_array_equal(native.done, mjx.done)


@pytest.mark.slow
def test_fast_solver_matches_mjx_one_step(tasks, native_fast):
    """Default (fast) settings: every step of the native trajectory re-run by both backends."""
    params, state, actions = tasks
    n = actions.shape[0]
    before = jax.tree_util.tree_map(
        lambda first, rest: jnp.concatenate([first[:, None], rest[:, :-1]], 1).reshape(n * HORIZON, -1),
        state,
        native_fast.state,
    )
    repeated = jax.tree_util.tree_map(lambda x: jnp.repeat(x, HORIZON, axis=0), params)
    inputs = (before, actions.reshape(n * HORIZON, 6), repeated)
    native = jax.jit(jax.vmap(lambda s, a, p: NATIVE.step(None, s, a, p)))(*inputs)
    mjx = jax.jit(jax.vmap(lambda s, a, p: MJX.step(None, s, a, p)))(*inputs)
    np.testing.assert_array_equal(native.state.qpos, native_fast.state.qpos.reshape(n * HORIZON, -1))
    error_qpos = np.abs(np.asarray(native.state.qpos) - np.asarray(mjx.state.qpos)).max(-1)
    error_qvel = np.abs(np.asarray(native.state.qvel) - np.asarray(mjx.state.qvel)).max(-1)
    assert error_qpos.max() < FAST_STEP_TOL["qpos"] and error_qvel.max() < FAST_STEP_TOL["qvel"]
    assert np.median(error_qpos) < FAST_STEP_MEDIAN_TOL["qpos"]
    assert np.median(error_qvel) < FAST_STEP_MEDIAN_TOL["qvel"]


def test_pipeline_nested_vmap_is_one_call_per_step(tasks):
    params = jax.tree_util.tree_map(lambda x: x[:3], tasks[0])
    env = WalkerEnv(backend="mujoco", horizon=12)
    act = lambda key, obs: jax.random.uniform(key, (6,), minval=-1.0, maxval=1.0)
    n_rollouts = 2
    keys = jax.random.split(jax.random.PRNGKey(5), (3, n_rollouts))
    one_task = lambda ks, p: jax.vmap(lambda k: real_rollout(env, p, act, k))(ks)
    engine = env.engine.host
    run = jax.jit(jax.vmap(one_task))
    jax.block_until_ready(run(keys, params))
    calls = engine.calls
    built = engine.models_built
    batch = jax.block_until_ready(run(keys, params))
    assert engine.calls - calls == env.horizon  # one host call per step for all 6 rollouts
    assert engine.models_built == built  # same tasks: no model rebuilt
    assert batch.obs.shape == (3, n_rollouts, env.horizon, 17)
    for leaf in jax.tree_util.tree_leaves(batch):
        assert np.isfinite(np.asarray(leaf, np.float64)).all()
    single = jax.jit(lambda k, p: real_rollout(env, p, act, k))
    for i, r in ((0, 0), (2, 1)):
        alone = single(keys[i, r], jax.tree_util.tree_map(operator.itemgetter(i), params))
        for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(batch), strict=True):
            np.testing.assert_array_equal(a, b[i, r])


@pytest.mark.slow
def test_meta_trainer_step_runs_on_native():
    env = WalkerEnv(backend="mujoco", horizon=10)
    trainer = MetaTrainer(env, TINY_NORML)
    state, metrics, log = jax.jit(trainer.step)(trainer.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    assert int(state.iteration) == 1 and not bool(metrics["update_skipped"])
    assert np.isfinite(float(metrics["outer_loss"])) and np.isfinite(float(metrics["pre_update_return"]))
    assert log.obs.shape == (2, 4, env.horizon, 17)


def test_diverged_step_is_held_and_done(tasks):
    params, state, actions = tasks
    qvel = state.qvel.at[0].set(jnp.nan).at[1].set(jnp.full(9, 1e6)).at[2].set(jnp.full(9, 1e11))
    start = state.replace(qvel=qvel)
    result = jax.jit(jax.vmap(lambda s, a, p: NATIVE.step(None, s, a, p)))(start, actions[:, 0], params)
    for i in (1, 2):
        assert result.done[i] and result.reward[i] == 0.0
        np.testing.assert_array_equal(result.state.qpos[i], start.qpos[i])
    assert result.done[0] and result.reward[0] == 0.0
    for leaf in (result.obs, result.reward, result.state.qpos):
        assert np.isfinite(np.asarray(leaf)[1:]).all()
    healthy = jax.jit(jax.vmap(lambda s, a, p: NATIVE.step(None, s, a, p)))(state, actions[:, 0], params)
    np.testing.assert_array_equal(result.state.qpos[3:], healthy.state.qpos[3:])  # others unaffected
    assert not result.done[3:].any()
    # the guarded steps are the ones results.json counts as diverged, and only those
    obs = jax.vmap(NATIVE.observe)(start)
    flagged = np.asarray(NATIVE.diverged(obs, result.reward, result.obs, result.done))
    np.testing.assert_array_equal(flagged, np.arange(len(flagged)) < 3)
    healthy_obs = jax.vmap(NATIVE.observe)(state)
    assert not np.asarray(NATIVE.diverged(healthy_obs, healthy.reward, healthy.obs, healthy.done)).any()


def test_task_models_and_cache():
    params = jax.tree_util.tree_map(np.asarray, NATIVE.task_params(jnp.arange(3)))
    flat = np.concatenate([getattr(params, f).reshape(3, -1) for f in walker_native.PARAM_FIELDS], 1)
    nominal = load_mj_model()
    stale = NATIVE.engine.host
    fresh = walker_native.NativeWalker(nthread=1)
    models = fresh.models_for(np.concatenate([flat, flat[:1]]))
    assert fresh.models_built == 3 and models[3] is models[0]
    assert fresh.models_for(np.concatenate([flat, flat[:1]])) is models and fresh.models_built == 3
    m = models[1]
    np.testing.assert_allclose(m.body_mass, nominal.body_mass * params.body_mass[1], rtol=1e-12)
    np.testing.assert_allclose(m.geom_friction, nominal.geom_friction * params.geom_friction[1], rtol=1e-12)
    np.testing.assert_array_equal(m.body_invweight0, nominal.body_invweight0)  # stale
    ref = scaled_model(take(params, 1))
    mujoco.mj_setConst(ref, mujoco.MjData(ref))
    np.testing.assert_allclose(m.body_subtreemass, ref.body_subtreemass, rtol=1e-12)
    recompute = walker_native.NativeWalker(invweight="recompute", nthread=1).task_model(flat[1])
    np.testing.assert_allclose(recompute.body_invweight0, ref.body_invweight0, rtol=1e-12)
    np.testing.assert_allclose(recompute.dof_invweight0, ref.dof_invweight0, rtol=1e-12)
    assert recompute.opt.iterations == stale.nominal.opt.iterations == NATIVE.iterations
    assert not np.allclose(recompute.body_invweight0, nominal.body_invweight0, rtol=1e-2)
    capped = walker_native.NativeWalker(nthread=1, max_models=2)
    capped.models_for(flat)
    assert len(capped._models) == 2
