"""Building blocks shared by the Walker tests (test_walker_env.py, test_walker_native.py)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mwcnp_jax.envs.walker import WalkerParams, load_mj_model
from mwcnp_jax.norml import NormlConfig

HORIZON = 20
N_SAMPLED = 4
CORNER_SIGNS = np.array([[-1, -1, -1, -1], [1, 1, 1, 1], [-1, 1, -1, 1], [1, -1, 1, -1]])
CONVERGED_SOLVER = dict(iterations=100, ls_iterations=50, eulerdamp=True)
CONVERGED_TOL = {
    "qpos": 5e-4,
    "qvel": 1e-2,
}  # MJX vs MuJoCo, converged solver: measured max 1.3e-5 and 2.1e-4
TINY_NORML = NormlConfig(
    gamma=0.99,
    inner_lr=1e-3,
    tasks_per_iteration=2,
    rollouts_per_task=2,
    policy_hidden=(8,),
    advantage_hidden=(8,),
    log_std_init=-1.0,
)  # a NoRML meta-iteration small enough to compile and run on any engine in a test


def concat(*trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *trees)


def take(tree, i):
    """Task ``i`` of a batched pytree, as float64 numpy arrays."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x[i], np.float64), tree)


def scan_rollout(env, state, params, actions):
    """Unbatched rollout ``actions [T, 6]`` -> StepResult with leaves ``[T, ...]``."""

    def body(state, action):
        result = env.step(None, state, action, params)
        return result.state, result

    return jax.lax.scan(body, state, actions)[1]


def scaled_model(params: WalkerParams, **solver) -> mujoco.MjModel:
    """Native model of one task by attribute writes (derived constants stay stale), built
    independently of the library's builders; ``solver``: ``load_mj_model``'s arguments."""
    model = load_mj_model(**solver)
    model.body_mass[:] *= params.body_mass
    model.body_inertia[:] *= params.body_inertia
    model.geom_friction[:] *= params.geom_friction
    model.dof_damping[:] *= params.dof_damping
    return model


def sampled_and_corner_tasks(env):
    """``N_SAMPLED`` sampled and the corner tasks: ``(params, state, obs, actions [n, T, 6])``."""
    params = concat(env.task_params(jnp.arange(N_SAMPLED)), env.corner_params(CORNER_SIGNS))
    n = N_SAMPLED + len(CORNER_SIGNS)
    state, obs = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), n), params)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (n, HORIZON, env.act_dim), minval=-1.0, maxval=1.0)
    return params, state, obs, actions
