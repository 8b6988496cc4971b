"""The environment API every task family follows.

An environment object holds only static configuration (dimensions, horizon, timing). Everything
that differs between tasks lives in a params pytree, so a batch of tasks is one pytree with a
leading task axis and ``jax.vmap`` runs thousands of them:

    params = env.task_params(jnp.arange(1000))                  # leaves: [1000, ...]
    state, obs = jax.vmap(env.reset)(keys, params)
    step = jax.vmap(env.step)(keys, state, actions, params)      # StepResult, leaves [1000, ...]

All methods are pure functions of their arguments and are not jitted inside: the caller adds
``vmap`` and ``jit`` at the outermost boundary.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from mwcnp_jax.ranges import check_ranges

PyTree = Any


class StepResult(NamedTuple):
    """What one environment step returns (unbatched shapes)."""

    state: PyTree
    obs: jax.Array  # [obs_dim] observation after the step
    reward: jax.Array  # [] reward of the step
    done: jax.Array  # [] bool: the step ended the episode (termination, not the horizon)


class Environment(abc.ABC):
    """A task family: pure reset/step over an explicit params pytree.

    Subclasses are frozen dataclasses whose fields are settings (``horizon`` and the task family's
    own), each numeric one with its valid interval in ``RANGES`` (see ``mwcnp_jax.ranges``). Fixed
    facts are class constants or properties, not settings: ``name``, ``obs_dim``, ``act_dim``,
    ``task_parameter_label``, ``n_tasks`` (the size of the task universe), ``target_task_ids``
    (held out of meta-training). Every environment is checked on construction by the one
    ``__post_init__`` here (:meth:`validate`).
    """

    name: ClassVar[str]  # the registry name (``mwcnp_jax.envs.make``)
    obs_dim: ClassVar[int]
    act_dim: ClassVar[int]
    task_parameter_label: ClassVar[str] = "task parameter"  # what describe_tasks measures, for axes
    horizon: int
    action_clip = 1.0  # ``step`` clips every action component to [-action_clip, action_clip]
    RANGES: ClassVar[dict[str, str]] = {"horizon": "(0, inf)"}

    def __post_init__(self) -> None:
        self.validate()

    @property
    @abc.abstractmethod
    def n_tasks(self) -> int:
        """Number of tasks in the universe that ``task_params`` indexes."""

    @property
    @abc.abstractmethod
    def target_task_ids(self) -> tuple[int, ...]:
        """Task indices held out of meta-training and used at test time."""

    @property
    def train_task_ids(self) -> jax.Array:
        """[n_train] int32 task indices available to meta-training (all but the targets)."""
        keep = jnp.ones(self.n_tasks, bool).at[jnp.asarray(self.target_task_ids)].set(False)
        return jnp.nonzero(keep, size=self.n_tasks - len(self.target_task_ids))[0].astype(jnp.int32)

    @abc.abstractmethod
    def task_params(self, task_ids: jax.Array) -> PyTree:
        """Task parameters for integer task ids ``[n]`` -> pytree with leaves ``[n, ...]``.

        Pure and traceable: it may be called inside ``jit`` with traced ids.
        """

    @abc.abstractmethod
    def reset(self, key: jax.Array, params: PyTree) -> tuple[PyTree, jax.Array]:
        """Start an episode of one task -> ``(state, obs [obs_dim])``."""

    @abc.abstractmethod
    def step(self, key: jax.Array, state: PyTree, action: jax.Array, params: PyTree) -> StepResult:
        """Advance one task by one step with ``action [act_dim]``."""

    @abc.abstractmethod
    def reward_from_obs(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """The reward of a transition given only observations (for imagined transitions) -> []."""

    def terminal_reward(self, reward: jax.Array, done: jax.Array) -> jax.Array:
        """The reward of a step given whether it ended the episode (real or imagined) -> [].

        Unchanged by default; an environment whose failing step earns another reward overrides it.
        """
        del done
        return reward

    @abc.abstractmethod
    def done_from_obs(self, next_obs: jax.Array) -> jax.Array:
        """The termination rule applied to an observation (for imagined transitions) -> [] bool."""

    def diverged(self, obs: jax.Array, reward: jax.Array, next_obs: jax.Array, done: jax.Array) -> jax.Array:
        """Which recorded real transitions ``[..., obs_dim]`` / ``[...]`` are steps whose physics
        diverged (counted in ``results.json``) -> ``[...]`` bool. None by default: an
        environment with a divergence guard recognises the steps it guarded."""
        del obs, reward, next_obs
        return jnp.zeros(jnp.shape(done), bool)

    def validate(self) -> None:
        """Refuse impossible static settings with a message naming the field (an environment
        with rules across its fields extends this)."""
        check_ranges(self, self.RANGES, "env")
        if self.n_tasks <= len(self.target_task_ids):
            raise ValueError(f"env has {self.n_tasks} tasks: none left for meta-training")

    def nominal_observation(self) -> jax.Array | None:
        """The observation ``[obs_dim]`` of the state a controller holds (the cart-pole's upright
        state), where a policy's local gains are read; None for an environment without one."""
        return None

    @abc.abstractmethod
    def describe_tasks(self, params: PyTree) -> jax.Array:
        """A scalar per task for plots and diagnostics (never read by a model) -> [n]."""
