"""The environment of a test's subprocess: the checkout importable, jax on as many simulated host
devices as the test asks for, and XLA's optimisation level as the tests or a user's run have it."""

import os
from pathlib import Path

ROOT = Path(__file__).parents[1]


def subprocess_env(devices: int | None = None, optimised: bool = False, **extra: str) -> dict[str, str]:
    """This process's environment with the checkout on ``PYTHONPATH`` and the ``extra`` variables.

    ``devices`` asks for that many host devices, in place of any device count ``XLA_FLAGS`` named;
    ``None`` leaves the count as it is. ``optimised`` also drops the flag that turns XLA's LLVM
    optimisation off for the tests (conftest), so the subprocess compiles as a user's run does."""
    flags = [
        flag
        for flag in os.environ.get("XLA_FLAGS", "").split()
        if not (devices is not None and "device_count" in flag)
        and not (optimised and "optimization_level" in flag)
    ]
    if devices is not None:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    return dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS=" ".join(flags), **extra)
