"""JAX's persistent compilation cache for the experiments and benchmarks: compiled programs are
kept on disk, so a second run of the same command loads them instead of compiling again.

The cache is on by default in the entry points (``experiments.cli.run_main``,
``python -m benchmarks``), in ``<user cache folder>/mwcnp_jax/jax`` (:func:`default_cache_dir`). Off with the
environment variable ``MWCNP_JAX_COMPILATION_CACHE=0`` or an experiment's
``--no-compilation-cache`` flag. A folder the user names with ``JAX_COMPILATION_CACHE_DIR`` (or
``jax.config.update("jax_compilation_cache_dir", ...)`` before the call) is kept, and so is a
minimum compile time set with ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ENV_SWITCH = "MWCNP_JAX_COMPILATION_CACHE"
"""The environment variable that turns the default cache off: ``0``, ``false``, ``no`` or
``off`` (any case)."""

MIN_COMPILE_TIME_S = 0.0
"""Programs that compile in less than this many seconds are not written to the cache: 0, every
program is (JAX's own default is 1 s), unless ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS``
says otherwise."""


def default_cache_dir() -> Path:
    """``<user cache folder>/mwcnp_jax/jax``: ``$XDG_CACHE_HOME`` or ``~/.cache`` on Linux and
    other POSIX systems, ``~/Library/Caches`` on macOS, ``%LOCALAPPDATA%`` on Windows."""
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local")
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "mwcnp_jax" / "jax"


def switched_off() -> bool:
    """Whether ``MWCNP_JAX_COMPILATION_CACHE`` turns the default cache off."""
    return os.environ.get(ENV_SWITCH, "").strip().lower() in ("0", "false", "no", "off")


def enable(cache_dir: Path | None = None) -> Path | None:
    """Turn JAX's persistent compilation cache on, in ``cache_dir`` (default
    :func:`default_cache_dir`), and return the folder in use; ``None`` (and nothing changed)
    when :func:`switched_off`. A cache folder already configured in JAX (for example through
    ``JAX_COMPILATION_CACHE_DIR``) is kept and returned. Call it before the first compile; a
    program compiled earlier is not cached."""
    if switched_off():
        return None
    import jax

    configured = jax.config.values["jax_compilation_cache_dir"]
    if configured:
        return Path(configured)
    path = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return path
