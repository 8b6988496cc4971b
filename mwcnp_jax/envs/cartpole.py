"""Cart-pole with a biased pole-angle sensor (NoRML's ``CartpoleSensorBias``), continuous force.

Classic cart-pole physics with explicit Euler steps (g 9.8, cart 1.0 kg, pole 0.1 kg, pole
half-length 0.5, tau 0.02, force ``10 * clip(a, -1, 1)``); reset ``U(-0.05, 0.05)^4``; reward 1
per step (``failure_reward`` on the step that fails); the episode ends on the **true** state:
``|x| >= 2.4`` or ``|theta| >= 12 deg``. The hidden task parameter is a bias ``b`` added to the
**observed** pole angle only: the sensed state is ``[x, x_dot, theta + b, theta_dot]``.

What the policy sees (``observation``):

* ``"full"``: the sensed state as it is.
* ``"reference"``: what the NoRML reference code feeds its policy. It range-normalises the sensed
  state with gym's CartPole bounds, ``2 (o - low) / (high - low) - 1``, in float32 bounds. Those
  bounds are twice the termination limits for the positions (4.8, 24 deg) and +-float32 max for
  the velocities, whose ``high - low`` overflows to inf: both velocities become exactly -1, and
  the policy sees only ``x / 4.8`` and ``(theta + b) / (24 deg)``.
* ``"scaled"``: the same scaling of the positions, the velocities kept as they are (separates
  the scaling from the hiding).

Because the observation hides ``b``, the angle half of the termination rule cannot be applied
exactly to an observation. :meth:`CartpoleEnv.done_from_obs` applies what is certain: the cart
position rule, and an observed angle beyond ``12 deg + max_bias`` (terminal whatever the bias),
both read back through the observation's scaling; an imagined rollout learns the rest from the
world model's termination head (``mwcnp_jax.cnp``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mwcnp_jax.envs.base import Environment, StepResult

GRAVITY = 9.8
CART_MASS = 1.0
POLE_MASS = 0.1
TOTAL_MASS = CART_MASS + POLE_MASS
HALF_LENGTH = 0.5
POLE_MASS_LENGTH = POLE_MASS * HALF_LENGTH
TAU = 0.02
FORCE_MAG = 10.0
X_LIMIT = 2.4
THETA_LIMIT = 12.0 * math.pi / 180.0

# gym's CartPole observation bounds, float32 like its Box: the positions' bounds are twice the
# termination limits, the velocities' float32 max. The velocities' range overflows float32 to inf,
# as it did in the reference normalisation.
GYM_OBS_HIGH = np.array(
    [2 * X_LIMIT, np.finfo(np.float32).max, 2 * THETA_LIMIT, np.finfo(np.float32).max], np.float32
)
GYM_OBS_LOW = -GYM_OBS_HIGH
with np.errstate(over="ignore"):
    GYM_OBS_RANGE = GYM_OBS_HIGH - GYM_OBS_LOW  # [9.6, inf, 48 deg, inf]
BOUNDED = np.isfinite(GYM_OBS_RANGE)  # [True, False, True, False]: x and theta
OBSERVATIONS = ("full", "reference", "scaled")


@struct.dataclass
class CartpoleParams:
    bias: jax.Array  # [] added to the observed pole angle (radians)


@struct.dataclass
class CartpoleState:
    physics: jax.Array  # [4] true (x, x_dot, theta, theta_dot)


def cartpole_physics(physics: jax.Array, force: jax.Array) -> jax.Array:
    """One explicit-Euler step of the classic equations, ``[4] -> [4]``."""
    x, x_dot, theta, theta_dot = physics
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    temp = (force + POLE_MASS_LENGTH * theta_dot**2 * sin) / TOTAL_MASS
    theta_acc = (GRAVITY * sin - cos * temp) / (HALF_LENGTH * (4.0 / 3.0 - POLE_MASS * cos**2 / TOTAL_MASS))
    x_acc = temp - POLE_MASS_LENGTH * theta_acc * cos / TOTAL_MASS
    return jnp.stack(
        [
            x + TAU * x_dot,
            x_dot + TAU * x_acc,
            theta + TAU * theta_dot,
            theta_dot + TAU * theta_acc,
        ]
    )


def sense(physics: jax.Array, bias: jax.Array) -> jax.Array:
    """The biased sensor reading ``[x, x_dot, theta + b, theta_dot]``."""
    return physics.at[2].add(bias)


def observe(sensed: jax.Array, observation: str) -> jax.Array:
    """A sensor reading ``[..., 4]`` as the policy sees it in mode ``observation`` (module doc)."""
    if observation == "full":
        return sensed
    low = np.where(BOUNDED, GYM_OBS_LOW, 0.0).astype(np.float32)
    span = np.where(BOUNDED, GYM_OBS_RANGE, 1.0).astype(np.float32)
    scaled = 2.0 * (sensed - low) / span - 1.0
    # the unbounded components: (o - low) / inf = 0, so 2 * 0 - 1 = -1 in the reference
    unbounded = jnp.full_like(sensed, -1.0) if observation == "reference" else sensed
    return jnp.where(BOUNDED, scaled, unbounded)


def sensed_positions(obs: jax.Array, observation: str) -> tuple[jax.Array, jax.Array]:
    """``(x, theta + b)`` read back from observations ``[..., 4]`` -> two ``[...]``."""
    position, angle = obs[..., 0], obs[..., 2]
    if observation == "full":
        return position, angle
    unscale = lambda o, i: GYM_OBS_LOW[i] + (o + 1.0) / 2.0 * GYM_OBS_RANGE[i]
    return unscale(position, 0), unscale(angle, 2)


def is_terminal(physics: jax.Array) -> jax.Array:
    """The termination rule on the true state."""
    return (jnp.abs(physics[0]) >= X_LIMIT) | (jnp.abs(physics[2]) >= THETA_LIMIT)


@dataclasses.dataclass(frozen=True)
class CartpoleEnv(Environment):
    """Cart-pole whose pole-angle sensor carries a hidden bias."""

    name: ClassVar[str] = "cartpole"
    obs_dim: ClassVar[int] = 4
    act_dim: ClassVar[int] = 1
    task_parameter_label: ClassVar[str] = "sensor bias (degrees)"
    horizon: int = 500
    """Steps per episode (unless the pole falls or the cart leaves the track earlier)."""
    num_tasks: int = 5000
    """Tasks in the universe: one sensor bias each."""
    max_bias_degrees: float = 8.0
    """Biases span ``linspace(-max, max, num_tasks)`` degrees (the reference code used 10)."""
    n_target_tasks: int = 10
    """Held-out target tasks of the evaluation, spread over the bias range."""
    observation: Literal["full", "reference", "scaled"] = "full"
    """What the policy sees: the sensed state, the reference's normalisation (velocities at -1),
    or that scaling with the velocities kept (module doc)."""
    failure_reward: float = 1.0
    """Reward of the step that fails (1: like every other step; 0: the reference's float(not done))."""

    # A bias of half a turn or more would show an upright pole as hanging.
    RANGES: ClassVar[dict[str, str]] = {
        **Environment.RANGES,
        "num_tasks": "(0, inf)",
        "max_bias_degrees": "[0, 180)",
        "n_target_tasks": "(0, inf)",
        "failure_reward": "(-inf, inf)",
    }

    def validate(self) -> None:
        super().validate()
        if self.n_target_tasks >= self.num_tasks:
            raise ValueError(
                f"env.n_target_tasks must be below num_tasks={self.num_tasks}, got {self.n_target_tasks}"
            )
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"env.observation must be one of {OBSERVATIONS}, got {self.observation!r}")

    @property
    def n_tasks(self) -> int:
        return self.num_tasks

    @property
    def target_task_ids(self) -> tuple[int, ...]:
        """Evenly spaced, centred ids: ``stride/2 + k * stride`` (symmetric biases)."""
        stride = self.num_tasks // self.n_target_tasks
        return tuple(stride // 2 + k * stride for k in range(self.n_target_tasks))

    def task_params(self, task_ids: jax.Array) -> CartpoleParams:
        limit = math.radians(self.max_bias_degrees)
        grid = jnp.linspace(-limit, limit, self.num_tasks, dtype=jnp.float32)
        return CartpoleParams(bias=grid[jnp.asarray(task_ids)])

    def _observe(self, physics: jax.Array, params: CartpoleParams) -> jax.Array:
        return observe(sense(physics, params.bias), self.observation)

    def reset(self, key: jax.Array, params: CartpoleParams):
        physics = jax.random.uniform(key, (4,), jnp.float32, -0.05, 0.05)
        return CartpoleState(physics), self._observe(physics, params)

    def step(self, key, state: CartpoleState, action, params: CartpoleParams) -> StepResult:
        del key
        force = FORCE_MAG * jnp.clip(action[0], -1.0, 1.0)
        physics = cartpole_physics(state.physics, force)
        done = is_terminal(physics)
        reward = self.terminal_reward(jnp.ones((), jnp.float32), done)
        return StepResult(CartpoleState(physics), self._observe(physics, params), reward, done)

    def reward_from_obs(self, obs, action, next_obs):
        return jnp.ones(next_obs.shape[:-1], next_obs.dtype)

    def terminal_reward(self, reward, done):
        return jnp.where(done, jnp.asarray(self.failure_reward, reward.dtype), reward)

    def done_from_obs(self, next_obs):
        """Terminal for certain: the cart rule, or an observed angle past ``12 deg + max_bias``."""
        angle_bound = THETA_LIMIT + math.radians(self.max_bias_degrees)
        position, angle = sensed_positions(next_obs, self.observation)
        return (jnp.abs(position) >= X_LIMIT) | (jnp.abs(angle) >= angle_bound)

    def nominal_observation(self) -> jax.Array:
        """The observation of the upright state at rest (all zero) with zero bias: ``[0, 0, 0, 0]``
        for ``"full"`` and ``"scaled"``, ``[0, -1, 0, -1]`` for ``"reference"``."""
        return self._observe(jnp.zeros(4, jnp.float32), CartpoleParams(bias=jnp.zeros((), jnp.float32)))

    def describe_tasks(self, params: CartpoleParams) -> jax.Array:
        return jnp.degrees(params.bias)
