"""The Walker's rules, independent of the physics engine: observation, reward, termination,
reset distribution and the divergence guard. Pure functions of one task (``vmap`` for batches).

Observation (17): ``qpos[1:]`` (torso height, torso angle, 6 joint angles) and
``clip(qvel, -10, 10)``; ``obs[8]`` is the forward velocity ``qvel[0]``.
Reward ``(x' - x) / dt + 1 - 1e-3 ||a||^2`` with ``dt = timestep * frame_skip``; done unless
``0.8 < height < 2`` and ``-1 < angle < 1``. Reset: ``qpos0`` and zero velocity plus
``U(-0.005, 0.005)`` noise on every coordinate.

Divergence: a step whose physics produces a non-finite or exploding (``|qvel| > 1e3``) state is
not kept: the state and observation stay those before the step, the reward is 0 and ``done`` is
True, so no NaN reaches the outputs.

``reward_from_obs`` cannot see ``x``: it uses the trapezoid estimate
``(obs[8] + next_obs[8]) / 2`` of the mean forward velocity over the step (exact up to the
curvature of ``x(t)`` within one env step, and up to the +-10 clipping of the observed velocity).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from mwcnp_jax.envs.base import StepResult
from mwcnp_jax.envs.walker.model import NQ, NV, WalkerState, nominal_qpos0

OBS_DIM, ACT_DIM = 17, 6
ALIVE_BONUS = 1.0
CTRL_COST = 1e-3
HEIGHT_RANGE = (0.8, 2.0)
ANGLE_RANGE = (-1.0, 1.0)
RESET_NOISE = 5e-3
QVEL_OBS_CLIP = 10.0
DIVERGED_QVEL = 1e3


def observe(state: WalkerState) -> jax.Array:
    """``[17]``: ``qpos[1:]`` and ``clip(qvel, -10, 10)``."""
    return jnp.concatenate([state.qpos[1:], jnp.clip(state.qvel, -QVEL_OBS_CLIP, QVEL_OBS_CLIP)])


def initial_state(key: jax.Array) -> WalkerState:
    """The reset distribution: ``qpos0`` and zero velocity plus uniform noise, no warm start."""
    key_pos, key_vel = jax.random.split(key)
    noise = functools.partial(jax.random.uniform, dtype=jnp.float32, minval=-RESET_NOISE, maxval=RESET_NOISE)
    return WalkerState(
        qpos=jnp.asarray(nominal_qpos0()) + noise(key_pos, (NQ,)),
        qvel=noise(key_vel, (NV,)),
        qacc_warmstart=jnp.zeros(NV, jnp.float32),
    )


def ctrl_cost(action: jax.Array) -> jax.Array:
    return CTRL_COST * jnp.sum(jnp.square(action), axis=-1)


def reward_from_obs(obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
    forward_velocity = 0.5 * (obs[..., 8] + next_obs[..., 8])
    return forward_velocity + ALIVE_BONUS - ctrl_cost(action)


def done_from_obs(next_obs: jax.Array) -> jax.Array:
    height, angle = next_obs[..., 0], next_obs[..., 1]
    healthy = (
        (height > HEIGHT_RANGE[0])
        & (height < HEIGHT_RANGE[1])
        & (angle > ANGLE_RANGE[0])
        & (angle < ANGLE_RANGE[1])
    )
    return ~healthy


def has_diverged(state: WalkerState) -> jax.Array:
    """[] bool: a non-finite or exploding (``|qvel| >= 1e3``) state."""
    finite = jnp.isfinite(state.qpos).all() & jnp.isfinite(state.qvel).all()
    return ~(finite & (jnp.abs(state.qvel) < DIVERGED_QVEL).all())


def is_guarded_step(obs: jax.Array, reward: jax.Array, next_obs: jax.Array, done: jax.Array) -> jax.Array:
    """``[...]`` bool: recorded transitions that the divergence guard of :func:`transition` made
    (the observation unchanged bit for bit, reward 0, done). A step of the physics changes the
    observation and earns the alive bonus, so no undiverged step looks like this."""
    held = (next_obs == obs) | (jnp.isnan(next_obs) & jnp.isnan(obs))
    return done & (reward == 0.0) & jnp.all(held, axis=-1)


def transition(state: WalkerState, action: jax.Array, next_state: WalkerState, dt: float) -> StepResult:
    """The env step's outputs given the physics' ``next_state``, with the divergence guard."""
    diverged = has_diverged(next_state)
    next_state = jax.tree_util.tree_map(lambda new, old: jnp.where(diverged, old, new), next_state, state)
    forward_velocity = (next_state.qpos[0] - state.qpos[0]) / dt
    reward = forward_velocity + ALIVE_BONUS - ctrl_cost(action)
    reward = jnp.where(diverged, 0.0, reward)
    obs = observe(next_state)
    done = diverged | done_from_obs(obs)
    return StepResult(next_state, obs, reward, done)
