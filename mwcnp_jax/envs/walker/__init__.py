"""Planar Walker2d with random physical parameters (``Walker2DRandParams``).

| module | what it holds |
|---|---|
| ``model.py`` | the MuJoCo model, dimensions, per-task multipliers (``WalkerParams``), the state, ``PhysicsConfig`` |
| ``rules.py`` | observation, reward, termination, reset, the divergence guard (engine-independent) |
| ``mjx_engine.py`` | the physics in MJX (pure JAX, differentiable) |
| ``native.py`` | the physics in native MuJoCo (C engine, multi-threaded, host callback) |
| ``env.py`` | ``WalkerEnv``: the env API, the engine chosen once at construction |
| ``brax_env.py`` | ``BraxWalker``: the env as a ``brax.envs.base.Env`` (``BRAX.md``; imports brax) |

Imports flow one way: ``model`` <- ``rules``, ``mjx_engine``, ``native`` <- ``env`` <- ``brax_env``.
"""

from mwcnp_jax.envs.walker import _quiet_mjx  # noqa: F401  (first: MJX's import-time notice)
from mwcnp_jax.envs.walker.env import BACKENDS, WalkerEnv
from mwcnp_jax.envs.walker.mjx_engine import apply_params, invweight0
from mwcnp_jax.envs.walker.model import (
    NBODY,
    NGEOM,
    NQ,
    NU,
    NV,
    XML_PATH,
    PhysicsConfig,
    WalkerParams,
    WalkerState,
    load_mj_model,
)
from mwcnp_jax.envs.walker.rules import ANGLE_RANGE, HEIGHT_RANGE

__all__ = [
    "ANGLE_RANGE",
    "BACKENDS",
    "HEIGHT_RANGE",
    "NBODY",
    "NGEOM",
    "NQ",
    "NU",
    "NV",
    "XML_PATH",
    "PhysicsConfig",
    "WalkerEnv",
    "WalkerParams",
    "WalkerState",
    "apply_params",
    "invweight0",
    "load_mj_model",
]
