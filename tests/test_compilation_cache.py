"""The experiments' persistent compilation cache: on by default in the user's cache folder, a
folder the user names kept, off with the environment variable or the flag."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from subprocess_env import ROOT, subprocess_env

from experiments import point
from experiments.cli import parse_config
from mwcnp_jax import compilation_cache

PROBE = """
import jax
from mwcnp_jax import compilation_cache
path = compilation_cache.enable()
jax.jit(lambda x: x * 2 + 1)(1.0).block_until_ready()
print(path)
"""


def probe(tmp_path: Path, **env: str) -> tuple[str, list[Path]]:
    """Run :data:`PROBE` without the tests' cache folder; -> (its printed folder, cache files)."""
    drop = ("JAX_COMPILATION_CACHE_DIR", compilation_cache.ENV_SWITCH)
    base = {k: v for k, v in subprocess_env().items() if k not in drop}
    base.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **env)
    done = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=ROOT, env=base, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    files = sorted(p for p in (tmp_path / "xdg").rglob("*") if p.is_file())
    return done.stdout.strip().splitlines()[-1], files


def test_the_cache_is_on_by_default_in_the_user_cache_folder(tmp_path):
    folder, files = probe(tmp_path)
    assert folder == str(tmp_path / "xdg" / "mwcnp_jax" / "jax")
    assert files and all(p.is_relative_to(Path(folder)) for p in files)


@pytest.mark.slow
def test_the_environment_variable_turns_it_off_and_a_named_folder_wins(tmp_path):
    folder, files = probe(tmp_path, MWCNP_JAX_COMPILATION_CACHE="off")
    assert folder == "None" and files == []
    named = tmp_path / "mine"
    folder, files = probe(tmp_path, JAX_COMPILATION_CACHE_DIR=str(named))
    assert folder == str(named) and files == [] and any(named.iterdir())


def test_the_flag_switches_the_cache_off_for_the_run(monkeypatch):
    monkeypatch.setenv(compilation_cache.ENV_SWITCH, "1")
    assert not compilation_cache.switched_off()
    parse_config(point.PRESETS, ["--preset", "quick", "--no-compilation-cache"], "prog")
    assert os.environ[compilation_cache.ENV_SWITCH] == "0" and compilation_cache.switched_off()


def test_the_default_folder_follows_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    if sys.platform not in ("win32", "darwin"):
        assert compilation_cache.default_cache_dir() == tmp_path / "mwcnp_jax" / "jax"
