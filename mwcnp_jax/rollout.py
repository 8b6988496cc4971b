"""Rollouts as ``lax.scan``: real ones in an environment and imagined ones in a learned model.

Both go through one scan (:func:`unroll`) over a transition function, so a model driven by the
true dynamics reproduces a real rollout exactly. Shapes are unbatched (``[T, ...]``); callers
``vmap`` over rollouts and tasks, or use :func:`batched_real_rollouts`.

Real rollouts are sampled one of two ways (:data:`SAMPLERS`), each a row of ``T = horizon``
steps:

* ``"episode"``: one episode per row; steps after its end are masked out.
* ``"window"``: the NoRML reference's sampler. The row steps the environment exactly ``T``
  times and resets it whenever an episode ends (by failure or after ``horizon`` steps), so it
  holds several episodes back to back; only completed episodes are kept (``mask``), the row's
  unfinished last one is masked out. ``time`` restarts at 0 with every episode.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mwcnp_jax.envs.base import Environment, PyTree, StepResult

ActFn = Callable[[jax.Array, jax.Array], jax.Array]  # (key, obs [obs_dim]) -> action [act_dim]
TransitionFn = Callable[[jax.Array, PyTree, jax.Array], StepResult]  # (key, state, action)


class Transition(NamedTuple):
    """A rollout of ``T`` steps (leading axes ``[..., T]`` once batched)."""

    obs: jax.Array  # [T, obs_dim]
    action: jax.Array  # [T, act_dim]
    reward: jax.Array  # [T]
    next_obs: jax.Array  # [T, obs_dim]
    done: jax.Array  # [T] bool: this step terminated the episode
    mask: jax.Array  # [T] bool: the step counts (happened, in a kept episode)
    time: jax.Array  # [T] int32: the step's index within its episode


def stack_trees(trees: Sequence[PyTree]) -> PyTree:
    """Stack same-structured pytrees on a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _select(keep_new: jax.Array, new: PyTree, old: PyTree) -> PyTree:
    return jax.tree_util.tree_map(lambda n, o: jnp.where(keep_new, n, o), new, old)


def unroll(
    transition_fn: TransitionFn,
    act_fn: ActFn,
    key: jax.Array,
    state: PyTree,
    obs: jax.Array,
    horizon: int,
) -> Transition:
    """Run ``horizon`` steps of ``transition_fn`` driven by ``act_fn``.

    After a step reports ``done`` the state is frozen and later steps get ``mask = False``; their
    entries are kept finite but must not be used (every loss and the dataset apply ``mask``).
    """

    def body(carry, step_key):
        state, obs, alive, time = carry
        act_key, env_key = jax.random.split(step_key)
        action = act_fn(act_key, obs)
        result = transition_fn(env_key, state, action)
        transition = Transition(obs, action, result.reward, result.obs, result.done, alive, time)
        next_alive = alive & ~result.done
        carry = (_select(alive, result.state, state), _select(alive, result.obs, obs), next_alive, time + 1)
        return carry, transition

    init = (state, obs, jnp.ones((), bool), jnp.zeros((), jnp.int32))
    _, transitions = jax.lax.scan(body, init, jax.random.split(key, horizon))
    return transitions


def real_rollout(
    env: Environment, params: PyTree, act_fn: ActFn, key: jax.Array, horizon: int | None = None
) -> Transition:
    """One episode of one task in the real environment -> Transition ``[T]``."""
    reset_key, run_key = jax.random.split(key)
    state, obs = env.reset(reset_key, params)
    step = lambda k, s, a: env.step(k, s, a, params)
    return unroll(step, act_fn, run_key, state, obs, horizon or env.horizon)


def window_rollout(
    env: Environment, params: PyTree, act_fn: ActFn, key: jax.Array, horizon: int | None = None
) -> Transition:
    """``horizon`` steps of one task with a reset after every episode -> Transition ``[T]``.

    Episodes end on ``done`` or after ``horizon`` steps; ``mask`` keeps the completed ones.
    """
    horizon = horizon or env.horizon

    def body(carry, step_key):
        state, obs, time = carry
        act_key, env_key, reset_key = jax.random.split(step_key, 3)
        action = act_fn(act_key, obs)
        result = env.step(env_key, state, action, params)
        ended = result.done | (time + 1 >= horizon)
        fresh_state, fresh_obs = env.reset(reset_key, params)
        carry = _select(
            ended, (fresh_state, fresh_obs, jnp.zeros_like(time)), (result.state, result.obs, time + 1)
        )
        return carry, (
            Transition(obs, action, result.reward, result.obs, result.done, jnp.ones((), bool), time),
            ended,
        )

    reset_key, run_key = jax.random.split(key)
    state, obs = env.reset(reset_key, params)
    init = (state, obs, jnp.zeros((), jnp.int32))
    _, (transitions, ended) = jax.lax.scan(body, init, jax.random.split(run_key, horizon))
    # a step belongs to a completed episode when an episode end lies at or after it
    completed = jax.lax.cummax(ended.astype(jnp.int32), reverse=True).astype(bool)
    return transitions._replace(mask=completed)


SAMPLERS = {"episode": real_rollout, "window": window_rollout}


ModelFn = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


def model_transition_fn(env: Environment, sample_transition: ModelFn) -> TransitionFn:
    """A transition function over observations from a learned model.

    ``sample_transition(key, obs, action) -> (next_obs, model_done)``. The episode ends when the
    model predicts termination or the environment's own rule fires on the predicted observation;
    the reward comes from the environment's rules on the predicted observation and that end.
    """

    def step(key, obs, action):
        next_obs, model_done = sample_transition(key, obs, action)
        finite = jnp.all(jnp.isfinite(next_obs))  # a non-finite prediction ends the rollout
        next_obs = jnp.where(finite, next_obs, obs)
        done = model_done | env.done_from_obs(next_obs) | ~finite
        reward = env.terminal_reward(env.reward_from_obs(obs, action, next_obs), done)
        return StepResult(next_obs, next_obs, jnp.where(finite, reward, 0.0), done)

    return step


def imagined_rollout(
    env: Environment,
    sample_transition: ModelFn,
    act_fn: ActFn,
    key: jax.Array,
    initial_obs: jax.Array,
    horizon: int | None = None,
) -> Transition:
    """One rollout in a learned model from ``initial_obs [obs_dim]`` -> Transition ``[T]``."""
    step = model_transition_fn(env, sample_transition)
    return unroll(step, act_fn, key, initial_obs, initial_obs, horizon or env.horizon)


def batched_real_rollouts(
    env: Environment,
    task_params: PyTree,
    make_act_fn: Callable[[PyTree], ActFn],
    policy_params: PyTree,
    key: jax.Array,
    n_rollouts: int,
    horizon: int | None = None,
    policy_per_task: bool = False,
    sampler: str = "episode",
) -> Transition:
    """``n_rollouts`` real rollouts in each task -> Transition ``[tasks, n_rollouts, T]``.

    ``task_params`` has a leading task axis; ``policy_params`` too when ``policy_per_task``.
    Task ``i`` draws from ``fold_in(key, i)``; ``sampler`` is a key of :data:`SAMPLERS`.
    """
    n_tasks = jax.tree_util.tree_leaves(task_params)[0].shape[0]
    rollout = SAMPLERS[sampler]

    def one_task(task_index, params, policy):
        act_fn = make_act_fn(policy)
        keys = jax.random.split(jax.random.fold_in(key, task_index), n_rollouts)
        return jax.vmap(lambda k: rollout(env, params, act_fn, k, horizon))(keys)

    policy_axis = 0 if policy_per_task else None
    return jax.vmap(one_task, in_axes=(0, 0, policy_axis))(jnp.arange(n_tasks), task_params, policy_params)


def physics_counts(env: Environment, rollouts: Transition) -> jax.Array:
    """``[2]`` int32: (diverged steps, steps) among the counted transitions of real ``rollouts``
    ``[..., T]`` (:meth:`Environment.diverged`)."""
    diverged = env.diverged(rollouts.obs, rollouts.reward, rollouts.next_obs, rollouts.done) & rollouts.mask
    return jnp.stack([diverged.sum(dtype=jnp.int32), rollouts.mask.sum(dtype=jnp.int32)])


def episode_return(transitions: Transition) -> jax.Array:
    """Undiscounted return of each rollout, masked -> ``transitions.reward.shape[:-1]``."""
    return jnp.sum(jnp.where(transitions.mask, transitions.reward, 0.0), axis=-1)


def episode_starts(transitions: Transition) -> jax.Array:
    """The first step of every kept episode -> ``[..., T]`` bool."""
    return transitions.mask & (transitions.time == 0)


def mean_episode_return(transitions: Transition) -> jax.Array:
    """Mean undiscounted return per kept episode over all of ``transitions [..., T]`` -> []."""
    n_episodes = jnp.maximum(jnp.sum(episode_starts(transitions)), 1)
    return jnp.sum(jnp.where(transitions.mask, transitions.reward, 0.0)) / n_episodes


def mean_episode_length(transitions: Transition) -> jax.Array:
    """Mean length of the kept episodes over all of ``transitions [..., T]`` -> []."""
    return jnp.sum(transitions.mask) / jnp.maximum(jnp.sum(episode_starts(transitions)), 1)


def first_episode(rollout: Transition) -> Transition:
    """Only the first episode of each row kept valid (a no-op for one-episode rows)."""
    return rollout._replace(mask=rollout.mask & (jnp.cumsum(episode_starts(rollout), -1) <= 1))
