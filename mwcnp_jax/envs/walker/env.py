"""``WalkerEnv``: the random-parameter Walker2d (``Walker2DRandParams``) behind the env API.

The model and its task distribution are in ``model.py``, the rules (observation, reward,
termination, reset, divergence guard) in ``rules.py``, the physics engines in ``mjx_engine.py``
(MJX: its JAX and its Warp implementations) and ``native.py`` (native MuJoCo through a host
callback). The engine is chosen once, when the env is built, from ``backend``: ``"mjx"``,
``"mujoco"``, ``"warp"`` or ``"auto"`` (default: ``"mujoco"`` when
``jax.default_backend() == "cpu"``, ``"warp"`` on an NVIDIA GPU with warp-lang installed, else
``"mjx"``: :func:`resolve_backend`); ``env.engine`` is it.
Task ``i`` draws from ``fold_in(PRNGKey(task_seed), i)``, so a task's parameters do not depend
on which other tasks are asked for.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Literal

import jax
import jax.numpy as jnp
from mujoco.mjx import warp as mjx_warp

from mwcnp_jax.envs.base import Environment, StepResult
from mwcnp_jax.envs.walker import model as walker_model
from mwcnp_jax.envs.walker import rules
from mwcnp_jax.envs.walker.mjx_engine import MjxEngine, WarpEngine
from mwcnp_jax.envs.walker.model import PhysicsConfig, WalkerParams, WalkerState
from mwcnp_jax.envs.walker.native import NativeEngine

BACKENDS = ("mjx", "mujoco", "warp", "auto")


def resolve_backend(backend: str) -> str:
    """``backend`` with "auto" resolved for this process's default JAX device: the fastest
    measured engine there (``benchmarks/RESULTS.md`` sections 5b, 5e, 5f): native MuJoCo on a
    CPU, Warp on an NVIDIA GPU where warp-lang is installed, else MJX's JAX implementation."""
    if backend != "auto":
        return backend
    if jax.default_backend() == "cpu":
        return "mujoco"
    nvidia = "nvidia" in jax.devices()[0].device_kind.lower()
    return "warp" if nvidia and mjx_warp.WARP_INSTALLED else "mjx"


@dataclasses.dataclass(frozen=True)
class WalkerEnv(Environment):
    """Walker2d whose masses, inertias, frictions and joint dampings are the hidden task."""

    name: ClassVar[str] = "walker"
    obs_dim: ClassVar[int] = rules.OBS_DIM
    act_dim: ClassVar[int] = rules.ACT_DIM
    task_parameter_label: ClassVar[str] = "total body mass / nominal"
    horizon: int = 200
    """Steps per episode (unless it terminates earlier)."""
    timestep: float = PhysicsConfig.timestep
    """Seconds per physics step."""
    frame_skip: int = PhysicsConfig.frame_skip
    """Physics steps per env step."""
    iterations: int = PhysicsConfig.iterations
    """Constraint solver (Newton) iterations."""
    ls_iterations: int = PhysicsConfig.ls_iterations
    """The solver's line-search iterations."""
    eulerdamp: bool = PhysicsConfig.eulerdamp
    """Implicit joint damping."""
    invweight: walker_model.InvweightMode = PhysicsConfig.invweight
    """Derived constants (body and dof invweight0): the nominal model's, or recomputed per task."""
    log_scale_limit: float = 3.0
    """Task multipliers are 1.5 ** U(-l, l) per element (joint damping 1.3 ** U(-l, l))."""
    task_seed: int = 0
    """Task i's parameters draw from fold_in(PRNGKey(task_seed), i)."""
    num_train_tasks: int = 40
    """Tasks available to meta-training."""
    num_target_tasks: int = 100
    """Held-out target tasks of the evaluation."""
    backend: Literal["auto", "mjx", "mujoco", "warp"] = "auto"
    """Physics engine: mjx (MJX's JAX implementation), mujoco (the native C engine via a host
    callback), warp (MJX's Warp implementation) or auto (mujoco on a CPU, warp on an NVIDIA GPU
    where warp-lang is installed, else mjx)."""
    warp_max_worlds: int = 16384
    """warp only: the most environments one step holds (its contact buffer)."""

    # log_scale_limit: multipliers span exp(+-limit); 3 is the reference's range, the widest the
    # divergence guard is tested at (tests/test_walker_env.py, every corner).
    RANGES: ClassVar[dict[str, str]] = {
        **Environment.RANGES,
        "timestep": "(0, inf)",
        "frame_skip": "(0, inf)",
        "iterations": "(0, inf)",
        "ls_iterations": "(0, inf)",
        "log_scale_limit": "[0, 3]",
        "task_seed": "[0, 2147483647]",
        "num_train_tasks": "(0, inf)",
        "num_target_tasks": "(0, inf)",
        "warp_max_worlds": "(0, inf)",
    }

    def __post_init__(self):
        super().__post_init__()
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        config = PhysicsConfig(
            self.timestep,
            self.frame_skip,
            self.iterations,
            self.ls_iterations,
            self.eulerdamp,
            self.invweight,
        )
        backend = resolve_backend(self.backend)
        if backend == "warp" and not mjx_warp.WARP_INSTALLED:
            raise ValueError("backend 'warp' needs warp-lang: pip install 'mujoco-mjx[warp]'")
        engine: MjxEngine | NativeEngine
        if backend == "mujoco":
            engine = NativeEngine(config)
        elif backend == "warp":
            engine = WarpEngine(config, self.warp_max_worlds)
        else:
            engine = MjxEngine(config)
        # Not a field: equality, hashing and the CLI see only the settings it is built from.
        object.__setattr__(self, "_engine", engine)

    @property
    def engine(self) -> MjxEngine | NativeEngine:
        """The physics engine of every step, picked at construction from ``backend``."""
        return self.__dict__["_engine"]

    @property
    def resolved_backend(self) -> str:
        """The physics backend a step uses: ``backend`` with "auto" resolved at construction."""
        return self.engine.name

    @property
    def dt(self) -> float:
        """Seconds per env step."""
        return self.timestep * self.frame_skip

    @property
    def n_tasks(self) -> int:
        return self.num_train_tasks + self.num_target_tasks

    @property
    def train_task_ids(self) -> jax.Array:
        """[40] int32: ids ``0 .. num_train_tasks - 1``."""
        return jnp.arange(self.num_train_tasks, dtype=jnp.int32)

    @property
    def target_task_ids(self) -> tuple[int, ...]:
        return tuple(range(self.num_train_tasks, self.n_tasks))

    def task_params(self, task_ids: jax.Array) -> WalkerParams:
        """Multipliers for ``task_ids [n]`` -> ``WalkerParams`` with leaves ``[n, ...]``.

        Drawn from ``PRNGKey(task_seed)`` under JAX's default PRNG, so a run's tasks are these
        under its ``prng_impl`` (``experiments.cli.default_prng``).
        """
        base_key = jax.random.PRNGKey(self.task_seed)
        return jax.vmap(
            lambda i: walker_model.sample_params(jax.random.fold_in(base_key, i), self.log_scale_limit)
        )(jnp.asarray(task_ids))

    def corner_params(self, signs: jax.Array) -> WalkerParams:
        """Every multiplier at a bound: ``signs [n, 4]`` in {-1, 1} for (mass, inertia,
        friction, damping) -> ``WalkerParams`` with leaves ``[n, ...]``."""
        return jax.vmap(lambda sign: walker_model.corner_params(sign, self.log_scale_limit))(
            jnp.asarray(signs, jnp.float32)
        )

    def observe(self, state: WalkerState) -> jax.Array:
        """``[17]``: ``qpos[1:]`` and ``clip(qvel, -10, 10)``."""
        return rules.observe(state)

    def reset(self, key: jax.Array, params: WalkerParams) -> tuple[WalkerState, jax.Array]:
        del params
        state = rules.initial_state(key)
        return state, self.observe(state)

    def step(self, key, state: WalkerState, action, params: WalkerParams) -> StepResult:
        del key
        next_state = self.engine.step(state, action, params)
        return rules.transition(state, action, next_state, self.dt)

    def reward_from_obs(self, obs, action, next_obs):
        return rules.reward_from_obs(obs, action, next_obs)

    def diverged(self, obs, reward, next_obs, done):
        return rules.is_guarded_step(obs, reward, next_obs, done)

    def done_from_obs(self, next_obs):
        return rules.done_from_obs(next_obs)

    def describe_tasks(self, params: WalkerParams) -> jax.Array:
        """[n] total mass of each task relative to the nominal walker."""
        body_mass = jnp.asarray(walker_model.nominal_body_mass())
        return (params.body_mass @ body_mass) / jnp.sum(body_mass)
