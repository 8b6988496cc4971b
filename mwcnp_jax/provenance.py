"""Where a result came from: the package versions, the device, the source commit and the command.

:func:`provenance` is the ``provenance`` entry of a run's ``results.json``; the benchmarks record
the same versions and command.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterable
from importlib import metadata
from pathlib import Path

import jax

PACKAGES = ("jax", "jaxlib", "flax", "optax", "numpy", "scipy", "mujoco", "mujoco-mjx", "brax", "tyro")
SOURCE_ROOT = Path(__file__).resolve().parents[1]  # the checkout holding mwcnp_jax/


def versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str | None]:
    """Python's and each package's installed version (None where not installed)."""
    out: dict[str, str | None] = {"python": sys.version.split()[0]}
    for name in packages:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def command() -> str:
    """The command line that started this process, as it would be typed."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    head = f"python -m {spec.name.removesuffix('.__main__')}" if spec else f"python {sys.argv[0]}"
    return " ".join([head, *sys.argv[1:]])


def devices() -> dict:
    """The JAX backend and its devices: ``{"backend", "device_kind", "n_devices"}``."""
    found = jax.devices()
    return {"backend": jax.default_backend(), "device_kind": found[0].device_kind, "n_devices": len(found)}


def device_memory() -> list[dict] | None:
    """Per accelerator, the most memory this process has held on it so far
    (``{"device", "peak_bytes_in_use", "bytes_limit"}``); None on CPUs, which report no such
    statistics."""
    out = []
    for device in jax.devices():
        stats = device.memory_stats() if device.platform != "cpu" else None
        if not stats or "peak_bytes_in_use" not in stats:
            return None
        out.append(
            {
                "device": str(device),
                "peak_bytes_in_use": int(stats["peak_bytes_in_use"]),
                "bytes_limit": int(stats.get("bytes_limit", 0)),
            }
        )
    return out


def git_commit(root: Path = SOURCE_ROOT) -> dict | None:
    """``{"commit", "dirty"}`` of the git checkout at ``root`` (dirty: tracked files differ from
    the commit), or None where ``root`` is not a git checkout or git is missing."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def computed_by() -> dict:
    """Where a piece of a run (a training chunk, an evaluation batch) is computed now:
    ``{"git": git_commit(), "device": the device kind}``; a resumed run's pieces may come from
    several sources or machines."""
    return {"git": git_commit(), "device": devices()["device_kind"]}


def distinct(items: Iterable[dict]) -> list[dict]:
    """The distinct ``items`` in the order they first appear."""
    seen: list[dict] = []
    for item in items:
        if item not in seen:
            seen.append(item)
    return seen


def sources(*histories: list[dict]) -> list[dict]:
    """The distinct ``git`` states (:func:`git_commit`) that the chunk rows of the given stage
    histories were computed at, in the order they first appear: a resumed run's chunks may
    come from several commits, or from edited sources (``dirty``)."""
    return distinct(
        row["git"]
        for history in histories
        for row in history
        if "chunk" in row and row.get("git") is not None
    )


def provenance(run_command: str | None = None) -> dict:
    """``{"command", "git", "versions", "devices"}``; ``run_command`` defaults to this process's."""
    return {
        "command": command() if run_command is None else run_command,
        "git": git_commit(),
        "versions": versions(),
        "devices": devices(),
    }
