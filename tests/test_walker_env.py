"""Walker2DRandParams on MJX: parity with native MuJoCo, batching, corner tasks, reward and done.

Parity is checked two ways (MJX runs in float32, native MuJoCo in float64):

* ``test_parity_converged_solver``: MJX with native MuJoCo's default solver settings (Newton, up
  to 100 iterations and 50 line-search steps with early exit, eulerdamp on; converged) against
  native MuJoCo at those defaults over
  20 env steps (80 physics steps) of random actions from the same state with the same task
  parameters: every observation coordinate within ``CONVERGED_TOL``. This checks the model, the
  parameter mapping, the observation and the reward, with nothing but float32 rounding between.
* ``test_parity_fast_solver_one_step``: the fast default settings (2 / 4, eulerdamp off) against
  the same native default solver, one env step at a time from the native trajectory's states (so
  errors do not compound through the chaos of falling): the median error stays at the level of
  explicit vs implicit damping, the worst step (an unconverged impact) within ``FAST_MAX_TOL``.
"""

from __future__ import annotations

import ast
import itertools
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from subprocess_env import subprocess_env
from walker_helpers import (
    CONVERGED_SOLVER,
    CONVERGED_TOL,
    HORIZON,
    N_SAMPLED,
    sampled_and_corner_tasks,
    scaled_model,
    scan_rollout,
    take,
)

from mwcnp_jax.envs import make
from mwcnp_jax.envs.walker import WalkerEnv, WalkerParams, WalkerState, invweight0, load_mj_model

# Measured on the 2-core CPU (jax 0.10.2, mujoco-mjx 3.17.0): median 1.6e-3 / 0.16, worst step
# 0.13 / 10.5 (qpos / qvel); the bounds leave about 2-3x.
FAST_MEDIAN_TOL = {"qpos": 5e-3, "qvel": 0.5}
FAST_MAX_TOL = {"qpos": 0.3, "qvel": 25.0}

ENV = WalkerEnv(backend="mjx")
CONVERGED_ENV = WalkerEnv(**CONVERGED_SOLVER, backend="mjx")


def native_rollout(env, params, qpos, qvel, actions):
    """-> (states before each step [T, 27] (qpos, qvel, warmstart), next (qpos, qvel) [T, 18])."""
    model = scaled_model(params, timestep=env.timestep, **CONVERGED_SOLVER)
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = qpos, qvel
    before, after = [], []
    for action in actions:
        before.append(np.concatenate([data.qpos, data.qvel, data.qacc_warmstart]))
        data.ctrl[:] = action
        for _ in range(env.frame_skip):
            mujoco.mj_step(model, data)
        after.append(np.concatenate([data.qpos, data.qvel]))
    return np.array(before), np.array(after)


@pytest.fixture(scope="module")
def tasks():
    """Sampled and corner tasks, initial states and random actions ``[n, T, 6]``."""
    return sampled_and_corner_tasks(ENV)


@pytest.fixture(scope="module")
def native(tasks):
    params, state, _, actions = tasks
    runs = [
        native_rollout(ENV, take(params, i), take(state.qpos, i), take(state.qvel, i), actions[i])
        for i in range(actions.shape[0])
    ]
    return np.stack([r[0] for r in runs]), np.stack([r[1] for r in runs])


@pytest.fixture(scope="module")
def fast_rollouts(tasks):
    params, state, _, actions = tasks
    return jax.jit(jax.vmap(lambda s, p, a: scan_rollout(ENV, s, p, a)))(state, params, actions)


@pytest.fixture(scope="module")
def batched_step():
    return jax.jit(jax.vmap(ENV.step, in_axes=(None, 0, 0, 0)))


def test_registry_and_task_split():
    env = make("walker")
    assert isinstance(env, WalkerEnv) and env.name == "walker"
    assert (env.obs_dim, env.act_dim, env.horizon, env.n_tasks) == (17, 6, 200, 140)
    assert env.train_task_ids.tolist() == list(range(40))
    assert env.target_task_ids == tuple(range(40, 140))
    assert env.dt == pytest.approx(0.016)


def test_task_params_are_per_task_streams_within_bounds():
    params = jax.jit(ENV.task_params)(jnp.arange(140))
    shapes = jax.tree_util.tree_map(jnp.shape, params)
    assert shapes == WalkerParams((140, 8), (140, 8, 3), (140, 8, 3), (140, 9))
    alone = jax.jit(ENV.task_params)(jnp.array([77]))
    assert all(
        np.array_equal(a[0], b[77])
        for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(params), strict=True)
    )
    for leaf, base in zip(jax.tree_util.tree_leaves(params), (1.5, 1.5, 1.5, 1.3), strict=True):
        exponent = np.log(np.asarray(leaf)) / np.log(base)
        assert exponent.min() >= -3.0 - 1e-4 and exponent.max() <= 3.0 + 1e-4
        assert exponent.std() > 1.5  # spread over the range, not a constant
    assert not np.allclose(params.body_mass[0], params.body_mass[1])
    other_seed = WalkerEnv(task_seed=1).task_params(jnp.arange(2))
    assert not np.allclose(other_seed.body_mass, params.body_mass[:2])


def test_reset_and_observation_layout(tasks):
    _, state, obs, _ = tasks
    qpos0 = load_mj_model().qpos0
    assert obs.shape == (8, 17) and state.qpos.shape == (8, 9)
    assert np.abs(state.qpos - qpos0).max() <= 0.005 and np.abs(state.qvel).max() <= 0.005
    assert np.abs(state.qpos - qpos0).max() > 0.001  # noise is there
    np.testing.assert_array_equal(obs[:, :8], state.qpos[:, 1:])
    np.testing.assert_array_equal(obs[:, 8:], state.qvel)
    big = WalkerState(state.qpos[0], jnp.arange(9.0) * 5 - 20, state.qacc_warmstart[0])
    np.testing.assert_array_equal(ENV.observe(big)[8:], np.clip(np.arange(9.0) * 5 - 20, -10, 10))


@pytest.mark.slow
def test_parity_converged_solver(tasks, native):
    params, state, _, actions = tasks
    result = jax.jit(jax.vmap(lambda s, p, a: scan_rollout(CONVERGED_ENV, s, p, a)))(state, params, actions)
    _, after = native
    np.testing.assert_allclose(result.state.qpos, after[..., :9], rtol=0, atol=CONVERGED_TOL["qpos"])
    np.testing.assert_allclose(result.state.qvel, after[..., 9:], rtol=0, atol=CONVERGED_TOL["qvel"])
    x_before = np.concatenate([state.qpos[:, None, 0], after[:, :-1, 0]], axis=1)
    reward = (after[..., 0] - x_before) / ENV.dt + 1.0 - 1e-3 * np.sum(np.square(actions), -1)
    np.testing.assert_allclose(result.reward, reward, rtol=0, atol=CONVERGED_TOL["qpos"] / ENV.dt)


@pytest.mark.slow
def test_parity_fast_solver_one_step(tasks, native, batched_step):
    params, _, _, actions = tasks
    before, after = native
    n, horizon = actions.shape[:2]
    flat = jnp.asarray(before.reshape(n * horizon, 27), jnp.float32)
    state = WalkerState(flat[:, :9], flat[:, 9:18], flat[:, 18:])
    repeated = jax.tree_util.tree_map(lambda x: jnp.repeat(x, horizon, axis=0), params)
    inputs = (state, actions.reshape(n * horizon, 6), repeated)
    inputs = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), inputs)
    result = batched_step(None, *inputs)
    error_qpos = np.abs(np.asarray(result.state.qpos) - after.reshape(-1, 18)[:, :9]).max(-1)
    error_qvel = np.abs(np.asarray(result.state.qvel) - after.reshape(-1, 18)[:, 9:]).max(-1)
    assert np.median(error_qpos) < FAST_MEDIAN_TOL["qpos"]
    assert np.median(error_qvel) < FAST_MEDIAN_TOL["qvel"]
    assert error_qpos.max() < FAST_MAX_TOL["qpos"] and error_qvel.max() < FAST_MAX_TOL["qvel"]


@pytest.mark.slow
def test_vmap_equals_loop(tasks, fast_rollouts):
    params, state, _, actions = tasks
    single = jax.jit(lambda s, p, a: scan_rollout(ENV, s, p, a))
    for i in (0, N_SAMPLED):  # one sampled task, one corner
        one = single(take(state, i), take(params, i), actions[i])
        pairs = zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(fast_rollouts), strict=True)
        for leaf_one, leaf_all in pairs:
            # Equal up to float32 reassociation, which the unconverged solver amplifies over
            # many steps: compare the first 5.
            np.testing.assert_allclose(leaf_one[:5], leaf_all[i, :5], rtol=1e-4, atol=1e-3)


@pytest.mark.slow
def test_outputs_finite_reward_and_done(tasks, fast_rollouts):
    params, state, _, actions = tasks
    result = fast_rollouts
    for leaf in jax.tree_util.tree_leaves(result):
        assert np.isfinite(np.asarray(leaf, np.float64)).all()
    x_before = np.concatenate([state.qpos[:, None, 0], result.state.qpos[:, :-1, 0]], axis=1)
    expected = (result.state.qpos[..., 0] - x_before) / ENV.dt + 1.0 - 1e-3 * np.sum(np.square(actions), -1)
    np.testing.assert_allclose(result.reward, expected, rtol=1e-5, atol=1e-3)
    height, angle = result.obs[..., 0], result.obs[..., 1]
    unhealthy = ~((height > 0.8) & (height < 2.0) & (angle > -1.0) & (angle < 1.0))
    np.testing.assert_array_equal(result.done, unhealthy)
    np.testing.assert_array_equal(ENV.done_from_obs(result.obs), unhealthy)
    assert result.done.any() and not result.done[:, 0].any()  # random actions fall, later
    obs_before = jnp.concatenate([jax.vmap(ENV.observe)(state)[:, None], result.obs[:, :-1]], 1)
    imagined = ENV.reward_from_obs(obs_before, actions, result.obs)
    assert np.isfinite(imagined).all()
    alive = ~np.cumsum(result.done, axis=1).astype(bool)  # steps up to the first fall
    gap = np.abs(np.asarray(imagined) - np.asarray(result.reward))[alive]
    assert np.median(gap) < 0.05 and gap.max() < 1.0


@pytest.mark.slow
def test_diverged_step_ends_episode_with_finite_outputs(tasks, batched_step):
    params, state, _, actions = tasks
    n = actions.shape[0]
    flat = lambda x: jnp.repeat(x, HORIZON, axis=0)  # same shapes as the compiled one-step call
    start = jax.tree_util.tree_map(flat, state)
    qvel = start.qvel.at[0].set(jnp.nan).at[1].set(jnp.full(9, 1e6))
    start = start.replace(qvel=qvel)
    inputs = (start, flat(actions[:, 0]), jax.tree_util.tree_map(flat, params))
    inputs = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), inputs)
    result = batched_step(None, *inputs)
    for leaf in (result.obs, result.reward, result.state.qpos):
        assert np.isfinite(np.asarray(leaf)[1:]).all()
    assert result.done[1] and result.reward[1] == 0.0
    np.testing.assert_array_equal(result.state.qpos[1], start.qpos[1])
    assert not result.done[2:n].any()
    # A NaN state is never produced by the env itself; fed one, it is held and flagged done.
    assert result.done[0] and result.reward[0] == 0.0


@pytest.mark.slow
def test_invweight0_recompute_matches_mj_setconst():
    params = take(ENV.task_params(jnp.array([3])), 0)
    model = jax.jit(WalkerEnv(invweight="recompute", backend="mjx").engine.task_model)(
        jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), params)
    )
    native_m = scaled_model(params, timestep=ENV.timestep, **CONVERGED_SOLVER)
    stale_body, stale_dof = native_m.body_invweight0.copy(), native_m.dof_invweight0.copy()
    mujoco.mj_setConst(native_m, mujoco.MjData(native_m))
    np.testing.assert_allclose(model.body_invweight0, native_m.body_invweight0, rtol=1e-4)
    np.testing.assert_allclose(model.dof_invweight0, native_m.dof_invweight0, rtol=1e-4)
    np.testing.assert_allclose(model.body_subtreemass, native_m.body_subtreemass, rtol=1e-5)
    assert not np.allclose(stale_body, native_m.body_invweight0, rtol=1e-2)  # it does change
    stale = ENV.engine.task_model(jax.tree_util.tree_map(jnp.asarray, params))
    np.testing.assert_allclose(stale.body_invweight0, stale_body, rtol=1e-6)
    np.testing.assert_allclose(stale.dof_invweight0, stale_dof, rtol=1e-6)
    body_w, dof_w = jax.jit(lambda: invweight0(*ENV.engine.nominal()))()
    np.testing.assert_allclose(body_w, load_mj_model().body_invweight0, rtol=1e-4)
    np.testing.assert_allclose(dof_w, load_mj_model().dof_invweight0, rtol=1e-4)


def test_corner_params_cover_all_bounds():
    signs = np.array(list(itertools.product([-1, 1], repeat=4)))
    corners = ENV.corner_params(signs)
    assert corners.body_mass.shape == (16, 8)
    np.testing.assert_allclose(corners.body_mass[0], 1.5**-3, rtol=1e-6)
    np.testing.assert_allclose(corners.dof_damping[-1], 1.3**3, rtol=1e-6)


NOMINAL_UNDER_PMAP = """
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from mwcnp_jax.envs.walker import WalkerEnv
env = WalkerEnv(backend="mjx")
jax.pmap(lambda x: (env.engine.nominal(), x)[1], axis_name="i")(jnp.zeros(2))  # first call under pmap
model, _ = env.engine.nominal()
x = jax.device_put(jnp.ones(2), NamedSharding(Mesh(np.array(jax.devices()), ("j",)), P("j")))
print(jax.jit(lambda x: model.opt.timestep * x + model.stat.meanmass)(x))
"""


@pytest.mark.slow
def test_nominal_model_first_built_under_pmap_works_with_another_mesh():
    env = subprocess_env(2)
    result = subprocess.run(
        [sys.executable, "-c", NOMINAL_UNDER_PMAP], capture_output=True, text=True, env=env, timeout=300
    )
    assert result.returncode == 0, result.stderr[-2000:]


def test_walker_package_imports_flow_one_way():
    """No module of the Walker package imports one that (transitively) imports it back."""
    package = Path(__file__).resolve().parents[1] / "mwcnp_jax" / "envs" / "walker"
    imports = {}
    for path in package.glob("*.py"):
        tree = ast.parse(path.read_text())
        names = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
        names |= {
            f"mwcnp_jax.envs.walker.{a.name}"
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) and node.module == "mwcnp_jax.envs.walker"
            for a in node.names
        }
        imports[path.stem] = {n.rsplit(".", 1)[1] for n in names if n.startswith("mwcnp_jax.envs.walker.")}
    assert imports["model"] == set() and "env" in imports["brax_env"]

    def reaches(start, target, seen=()):
        return any(
            m == target or (m not in seen and reaches(m, target, seen + (m,))) for m in imports.get(start, ())
        )

    assert not [m for m in imports if m != "__init__" and reaches(m, m)]
