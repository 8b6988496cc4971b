"""Environment registry: ``make(name, **config)`` builds an environment by name."""

from __future__ import annotations

import importlib

from mwcnp_jax.envs.base import Environment, StepResult
from mwcnp_jax.errors import MwcnpError

_REGISTRY = {
    "point": ("mwcnp_jax.envs.point", "PointEnv"),
    "cartpole": ("mwcnp_jax.envs.cartpole", "CartpoleEnv"),
    "walker": ("mwcnp_jax.envs.walker", "WalkerEnv"),
}

ENV_NAMES = tuple(_REGISTRY)


class UnknownEnvironmentError(MwcnpError, ValueError):
    """No environment is registered under the name asked for."""


def env_class(name: str) -> type[Environment]:
    """The environment class registered as ``name``."""
    if name not in _REGISTRY:
        raise UnknownEnvironmentError(f"unknown environment {name!r}; choose one of {', '.join(ENV_NAMES)}")
    module_name, class_name = _REGISTRY[name]
    return getattr(importlib.import_module(module_name), class_name)


def make(name: str, **config) -> Environment:
    """Build the environment registered as ``name`` with static ``config`` fields."""
    return env_class(name)(**config)


__all__ = ["Environment", "StepResult", "make", "env_class", "ENV_NAMES", "UnknownEnvironmentError"]
