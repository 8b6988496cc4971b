"""Spreading batch axes over devices with ``jax.sharding``.

One 1-D mesh over all visible devices (axis ``"batch"``) carries whichever leading axis a stage
batches: the tasks of a meta-iteration, the target tasks of an evaluation, the task batches of a
CNP step. :func:`constrain` marks that axis as sharded inside a jitted function and XLA's
partitioner spreads the work; parameters stay replicated. With one device :func:`batch_mesh`
returns ``None`` and every call here is the identity, so a single device costs nothing.

Multi-host runs: call ``jax.distributed.initialize()`` in every process before anything else
(see docs/recipes.md, "Many seeds and devices"); ``jax.devices()`` then lists every host's devices and the same mesh spans them.
"""

from __future__ import annotations

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mwcnp_jax.errors import MwcnpError, PrecisionError

AXIS = "batch"


class DeviceError(MwcnpError, RuntimeError):
    """No device of the requested platform (``JAX_PLATFORMS``) can be initialised."""


def check_precision() -> None:
    """Raise :class:`~mwcnp_jax.errors.PrecisionError` when JAX runs in 64-bit mode
    (``JAX_ENABLE_X64``, or ``jax_enable_x64`` set in code): every model, checkpoint and dataset
    of mwcnp_jax is float32."""
    if jax.config.read("jax_enable_x64"):
        raise PrecisionError(
            "JAX_ENABLE_X64 (jax_enable_x64) is on; mwcnp_jax runs in float32 only: unset JAX_ENABLE_X64"
        )


def available_devices() -> list:
    """``jax.devices()``, or a one-line ``DeviceError`` when the backend cannot start (e.g.
    ``JAX_PLATFORMS=cuda`` on a machine without a GPU, which jax 0.10 reports as a bare
    ``AssertionError``)."""
    try:
        return list(jax.devices())
    except (RuntimeError, AssertionError) as err:
        lines = str(err).splitlines()
        wanted = getattr(jax.config, "jax_platforms", None) or "default"
        missing = f"no {wanted} backend started (its plugin is not installed or it finds no device)"
        reason = lines[0].split(" (set JAX_PLATFORMS")[0] if lines else missing
        raise DeviceError(f"no usable JAX device (JAX_PLATFORMS={wanted}): {reason}") from None


def backend_failure() -> DeviceError | None:
    """The :class:`DeviceError` :func:`available_devices` raises on this machine, or None where
    a backend starts."""
    try:
        available_devices()
    except DeviceError as err:
        return err
    return None


def batch_mesh(devices=None) -> Mesh | None:
    """A 1-D mesh over ``devices`` (default: all), or ``None`` for a single device."""
    devices = list(jax.devices() if devices is None else devices)
    if len(devices) < 2:
        return None
    return Mesh(devices, (AXIS,))


def constrain(tree, mesh: Mesh | None):
    """Shard the leading axis of every leaf whose leading size divides evenly over ``mesh``.

    Other leaves (scalars, uneven sizes) are left to the partitioner. Use inside ``jit``.
    """
    if mesh is None:
        return tree
    sharded = NamedSharding(mesh, PartitionSpec(AXIS))

    def one(x):
        if getattr(x, "ndim", 0) >= 1 and x.shape[0] % mesh.size == 0:
            return jax.lax.with_sharding_constraint(x, sharded)
        return x

    return jax.tree_util.tree_map(one, tree)


def to_host(tree):
    """Fetch ``tree`` as numpy arrays; across hosts, gather every process's shards first."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)
