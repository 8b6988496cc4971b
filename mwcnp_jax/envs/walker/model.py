"""The Walker2d model, its per-task parameters, its state and its physics settings.

Model: the gym / gymnasium Walker2d (``assets/walker2d.xml``: 7 bodies plus the world, 9 dofs,
6 hinge motors with gear 100 and ``ctrl`` clipped to ``[-1, 1]``), Euler integration.

Tasks follow ``rand_param_envs.base.RandomEnv.sample_tasks`` (the reference of the paper): every
element of the full model arrays gets its own multiplier,

* ``body_mass [8]`` and ``body_inertia [8, 3]``: ``1.5 ** U(-3, 3)``,
* ``geom_friction [8, 3]``: ``1.5 ** U(-3, 3)`` per geom *and* per component (sliding,
  torsional, rolling), the floor geom included,
* ``dof_damping [9]``: ``1.3 ** U(-3, 3)``.

As in the reference the world body (index 0, zero mass and inertia) and the root dofs (zero
damping) get multipliers too, which has no effect. The floor's friction multiplier does matter:
MuJoCo combines the two geoms of a contact by the element-wise maximum. With ``condim=3`` only
the sliding component acts.

Derived constants. MuJoCo's ``mj_setConst`` derives ``body_invweight0``, ``dof_invweight0`` and
``body_subtreemass`` from masses and inertias; the constraint solver reads the first two to set
the softness (regulariser ``R``) of contact and joint-limit constraints. The reference changed
``model.body_mass`` etc. through mujoco-py attribute writes and never called ``mj_setConst``, so
its constraint softness stayed that of the nominal walker. ``PhysicsConfig.invweight`` chooses:
``"stale"`` (default) keeps the nominal values, as the reference did and as native MuJoCo does
after plain attribute writes; ``"recompute"`` recomputes them from the task's model at ``qpos0``
exactly as ``mj_setConst`` does. ``body_subtreemass`` is always recomputed (a cheap sum).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import typing
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

XML_PATH = os.path.join(os.path.dirname(os.path.dirname(__file__)), "assets", "walker2d.xml")

NBODY, NGEOM, NQ, NV, NU = 8, 8, 9, 9, 6
InvweightMode = Literal["stale", "recompute"]
INVWEIGHT_MODES: tuple[str, ...] = typing.get_args(InvweightMode)
PARAM_FIELDS = ("body_mass", "body_inertia", "geom_friction", "dof_damping")
PARAM_SIZES = (NBODY, NBODY * 3, NGEOM * 3, NV)  # flattened sizes, in PARAM_FIELDS order


@struct.dataclass
class WalkerParams:
    """Per-element multipliers of the nominal model's arrays (one task; batched: leading axis)."""

    body_mass: jax.Array  # [8]
    body_inertia: jax.Array  # [8, 3]
    geom_friction: jax.Array  # [8, 3]
    dof_damping: jax.Array  # [9]


@struct.dataclass
class WalkerState:
    qpos: jax.Array  # [9] rootx, rootz (torso height), rooty (torso angle), 6 joint angles
    qvel: jax.Array  # [9]
    qacc_warmstart: jax.Array  # [9] the constraint solver's warm start, as native MuJoCo keeps it


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """What every physics engine of the Walker needs: timing, solver options, derived constants.

    ``frame_skip`` physics steps of ``timestep`` seconds make one env step. The solver settings
    apply to every engine alike (native MuJoCo's own defaults are
    ``iterations=100, ls_iterations=50, eulerdamp=True``).
    """

    timestep: float = 0.004
    frame_skip: int = 4
    iterations: int = 2
    ls_iterations: int = 4
    eulerdamp: bool = False
    invweight: InvweightMode = "stale"

    def __post_init__(self):
        if self.invweight not in INVWEIGHT_MODES:
            raise ValueError(f"invweight must be one of {INVWEIGHT_MODES}, got {self.invweight!r}")


def load_mj_model(
    timestep: float = 0.004, iterations: int = 2, ls_iterations: int = 4, eulerdamp: bool = False
) -> mujoco.MjModel:
    """The nominal native model with the given timing and solver options (fresh copy)."""
    model = mujoco.MjModel.from_xml_path(XML_PATH)
    model.opt.timestep = timestep
    model.opt.iterations = iterations
    model.opt.ls_iterations = ls_iterations
    if not eulerdamp:
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    dims = (model.nbody, model.ngeom, model.nq, model.nv, model.nu)
    assert dims == (NBODY, NGEOM, NQ, NV, NU), dims
    return model


def load_config_model(config: PhysicsConfig) -> mujoco.MjModel:
    """``load_mj_model`` with ``config``'s timing and solver options."""
    return load_mj_model(config.timestep, config.iterations, config.ls_iterations, config.eulerdamp)


@functools.cache
def ancestor_matrix() -> np.ndarray:
    """[nbody, nbody] with ``[i, j] = 1`` iff body ``j`` is ``i`` or in ``i``'s subtree."""
    parent = mujoco.MjModel.from_xml_path(XML_PATH).body_parentid
    inside = np.eye(NBODY, dtype=np.float32)
    for body in range(NBODY - 1, 0, -1):
        inside[parent[body]] += inside[body]
    return np.minimum(inside, 1.0)


@functools.cache
def nominal_qpos0() -> np.ndarray:
    """[9] float32: the nominal model's reference configuration."""
    return mujoco.MjModel.from_xml_path(XML_PATH).qpos0.astype(np.float32)


@functools.cache
def nominal_body_mass() -> np.ndarray:
    """[8] float32: the nominal model's body masses."""
    return mujoco.MjModel.from_xml_path(XML_PATH).body_mass.astype(np.float32)


def sample_params(key: jax.Array, log_scale_limit: float) -> WalkerParams:
    """One task's multipliers: ``1.5 ** U(-l, l)`` (damping ``1.3 ** U(-l, l)``) per element."""
    keys = jax.random.split(key, 4)

    def exponent(k, shape):
        return jax.random.uniform(k, shape, jnp.float32, -log_scale_limit, log_scale_limit)

    return WalkerParams(
        body_mass=1.5 ** exponent(keys[0], (NBODY,)),
        body_inertia=1.5 ** exponent(keys[1], (NBODY, 3)),
        geom_friction=1.5 ** exponent(keys[2], (NGEOM, 3)),
        dof_damping=1.3 ** exponent(keys[3], (NV,)),
    )


def corner_params(sign: jax.Array, log_scale_limit: float) -> WalkerParams:
    """Every multiplier at a bound: ``sign [4]`` in {-1, 1} for (mass, inertia, friction,
    damping) -> one task's ``WalkerParams``."""
    return WalkerParams(
        body_mass=jnp.full(NBODY, 1.5 ** (log_scale_limit * sign[0])),
        body_inertia=jnp.full((NBODY, 3), 1.5 ** (log_scale_limit * sign[1])),
        geom_friction=jnp.full((NGEOM, 3), 1.5 ** (log_scale_limit * sign[2])),
        dof_damping=jnp.full(NV, 1.3 ** (log_scale_limit * sign[3])),
    )


def nominal_params() -> WalkerParams:
    """The nominal walker's multipliers (all ones), unbatched."""
    return WalkerParams(
        body_mass=jnp.ones(NBODY, jnp.float32),
        body_inertia=jnp.ones((NBODY, 3), jnp.float32),
        geom_friction=jnp.ones((NGEOM, 3), jnp.float32),
        dof_damping=jnp.ones(NV, jnp.float32),
    )
