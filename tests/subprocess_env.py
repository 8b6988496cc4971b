"""The environment of a test's subprocess that runs jax on several simulated host devices."""

import os
from pathlib import Path

ROOT = Path(__file__).parents[1]


def subprocess_env(devices: int, optimised: bool = False) -> dict[str, str]:
    """This process's environment, the checkout on ``PYTHONPATH``, and ``XLA_FLAGS`` asking for
    ``devices`` host devices in place of any device count it named. ``optimised`` also drops the
    flag that turns XLA's LLVM optimisation off for the tests (conftest), so the subprocess
    compiles as a user's run does."""
    flags = [
        flag
        for flag in os.environ.get("XLA_FLAGS", "").split()
        if "device_count" not in flag and not (optimised and "optimization_level" in flag)
    ]
    flags.append(f"--xla_force_host_platform_device_count={devices}")
    return dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS=" ".join(flags))
