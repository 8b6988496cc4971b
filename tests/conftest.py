"""Shared fixtures: tiny configs, compiled functions built once per test session, and the one
tiny finished point run (``point_run``, :mod:`shared_run`) built once per test run.

Compiled programs are also kept on disk (JAX's persistent compilation cache, in
``.pytest_cache/jax_compilation_cache`` unless ``JAX_COMPILATION_CACHE_DIR`` names another
folder): the experiment subprocesses the tests start read it through the environment, so a
program compiled once is not compiled again by the next process or the next test run.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from pathlib import Path

# Before jax is imported, so that this process and every subprocess a test starts use the cache.
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", str(Path(__file__).parents[1] / ".pytest_cache" / "jax_compilation_cache")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")  # small CPU programs too
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
# The tests run tiny programs once or a few times each, so XLA's time goes to compiling them, not
# running them: LLVM's optimisation passes off (level 0 of 0-3) compile them sooner. Subprocesses
# inherit the flag; a level the caller's XLA_FLAGS already sets is kept.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()

import jax  # noqa: E402
import pytest  # noqa: E402
import shared_run  # noqa: E402

from mwcnp_jax.envs.point import PointEnv  # noqa: E402
from mwcnp_jax.norml import REFERENCE_CONFIGS, MetaTrainer  # noqa: E402


@pytest.fixture(scope="session")
def point_env() -> PointEnv:
    return PointEnv()


@pytest.fixture(scope="session")
def tiny_norml():
    return dataclasses.replace(
        REFERENCE_CONFIGS["point_norml"], n_iterations=20, tasks_per_iteration=3, rollouts_per_task=4
    )


@pytest.fixture(scope="session")
def point_trainer(point_env, tiny_norml) -> MetaTrainer:
    return MetaTrainer(point_env, tiny_norml)


@pytest.fixture(scope="session")
def trained_state(point_trainer):
    """A meta-train state after 20 tiny iterations, and the logged task batches."""
    run = jax.jit(point_trainer.run, static_argnums=2)
    state = point_trainer.init(jax.random.PRNGKey(0))
    return run(state, jax.random.PRNGKey(1), 20)


def _shared_folder(config) -> Path:
    """A folder of this test run that every pytest-xdist worker of it names alike: beside the
    workers' own temporary folders, in the run's base temporary folder (which pytest removes
    with its older runs'); one of its own without xdist, removed when the session ends."""
    if hasattr(config, "workerinput") and config.option.basetemp:
        return Path(config.option.basetemp).parent / "shared_point_run"
    return Path(tempfile.gettempdir()) / f"mwcnp-tests-{os.getpid()}" / "shared_point_run"


def pytest_sessionfinish(session):
    if not hasattr(session.config, "workerinput"):
        shutil.rmtree(_shared_folder(session.config).parent, ignore_errors=True)


def pytest_collection_finish(session):
    """Start building the shared finished run as soon as it is known to be needed."""
    if any("point_run" in getattr(item, "fixturenames", ()) for item in session.items):
        shared_run.start(_shared_folder(session.config))


@pytest.fixture(scope="session")
def point_run(request) -> Path:
    """The tiny finished point run of :mod:`shared_run`, built once for all workers; read-only."""
    return shared_run.wait(_shared_folder(request.config))
