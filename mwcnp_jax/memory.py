"""Refuse work that cannot fit: XLA's memory estimate of a compiled step against what is free.

A stage compiles its jitted chunk before the first call (``jax.jit(f).lower(*args).compile()``,
which the call then finds in jit's cache) and reads the compiled program's buffer sizes (arguments,
outputs, temporaries: XLA's buffer assignment from the shapes). Free memory is the host's
``MemAvailable`` (``/proc/meminfo``) on a CPU, and ``bytes_limit - bytes_in_use`` of the
fullest accelerator otherwise; the environment variable ``MWCNP_JAX_FREE_BYTES`` (an integer)
replaces both (a fake budget, for tests). Where none is known, nothing is checked.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax

from mwcnp_jax.errors import MwcnpError

GIB = 2.0**30

FREE_BYTES_ENV = "MWCNP_JAX_FREE_BYTES"
"""The environment variable that, set to an integer, is the free memory every check assumes."""


class MemoryBudgetError(MwcnpError, RuntimeError):
    """A compiled step needs more memory than the devices have free."""


def host_available_bytes(meminfo: Path = Path("/proc/meminfo")) -> int | None:
    """``MemAvailable`` of the host in bytes, or None where the kernel does not report it."""
    try:
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def available_bytes(devices: list) -> int | None:
    """Free memory for one program on ``devices``: on CPUs the host's, shared by all of them;
    on accelerators the smallest free amount of any one device (a program runs on each).
    ``MWCNP_JAX_FREE_BYTES``, where set, is returned instead (``ValueError`` if not an integer)."""
    fake = os.environ.get(FREE_BYTES_ENV)
    if fake is not None:
        try:
            return int(fake)
        except ValueError:
            raise ValueError(f"{FREE_BYTES_ENV} must be an integer number of bytes, got {fake!r}") from None
    if all(d.platform == "cpu" for d in devices):
        return host_available_bytes()
    free = []
    for device in devices:
        stats = device.memory_stats() or {}
        if "bytes_limit" not in stats:
            return None
        free.append(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    return min(free) if free else None


def needed_bytes(compiled: Any, devices: list) -> int:
    """Bytes a compiled program holds at once: arguments, outputs and temporaries, per device;
    times the device count on CPUs, whose devices share the host's memory."""
    stats = compiled.memory_analysis()
    per_device = (
        stats.argument_size_in_bytes
        + stats.output_size_in_bytes
        + stats.temp_size_in_bytes
        - stats.alias_size_in_bytes
    )
    return per_device * (len(devices) if all(d.platform == "cpu" for d in devices) else 1)


def check_memory(fn, args: tuple, what: str, advice: str, devices: list | None = None) -> None:
    """Compile the jitted ``fn`` for ``args`` and refuse (``MemoryBudgetError``, naming the
    estimate) when the program cannot fit. The compile is the one ``fn(*args)`` would do: jit's
    compilation cache serves the call after."""
    devices = list(jax.devices() if devices is None else devices)
    free = available_bytes(devices)
    if free is None:
        return
    needed = needed_bytes(fn.lower(*args).compile(), devices)
    if needed > free:
        raise MemoryBudgetError(
            f"{what} needs about {needed / GIB:.2f} GiB of memory, "
            f"{free / GIB:.2f} GiB is free on {devices[0].platform}; {advice}"
        )


def is_out_of_memory(err: BaseException) -> bool:
    """Whether ``err`` is XLA's out-of-memory error (``RESOURCE_EXHAUSTED``) of a device."""
    return isinstance(err, jax.errors.JaxRuntimeError) and "RESOURCE_EXHAUSTED" in str(err)
