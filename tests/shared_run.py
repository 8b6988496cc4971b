"""The one tiny finished point run that the tests share, built once per test run.

``python -m experiments.point`` in a subprocess, as a user starts it, with :data:`TINY_POINT`
(2 training seeds, 40 meta-iterations in two chunks, a 100-step CNP, 2 evaluation seeds). The
first pytest-xdist worker whose tests need it starts the build in the background as soon as its
tests are collected (``conftest.pytest_collection_finish``), so the build overlaps the other
tests; the ``point_run`` fixture waits for it. The run is read-only: a test that writes into a
run folder works on a copy (:func:`copy_run`).

``python tests/shared_run.py FOLDER`` builds the run into ``FOLDER/run`` and writes the exit
status to ``FOLDER/returncode`` last (stdout and stderr beside it)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

from filelock import FileLock

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from subprocess_env import subprocess_env  # noqa: E402

TINY_POINT = [
    "--preset",
    "quick",
    "--seeds",
    "2",
    "--norml.n-iterations",
    "40",
    "--meta-chunk-iterations",
    "20",
    "--cnp.n-steps",
    "100",
    "--cnp.steps-per-chunk",
    "50",
    "--eval.n-seeds",
    "2",
    "--eval.n-eval-rollouts",
    "4",
]


def start(folder: Path) -> None:
    """Start building the run into ``folder/run`` in the background, unless a process of this
    test run already has."""
    folder.mkdir(parents=True, exist_ok=True)
    with FileLock(str(folder / "start.lock")):
        if (folder / "started").exists():
            return
        (folder / "started").write_text("")
        subprocess.Popen(
            [sys.executable, __file__, str(folder)],
            cwd=ROOT,
            env=subprocess_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )


def wait(folder: Path, timeout_s: float = 1800.0) -> Path:
    """The finished run folder, once the build has ended; AssertionError (with the build's stderr)
    if it failed or did not end within ``timeout_s``."""
    start(folder)
    deadline = time.monotonic() + timeout_s
    while not (folder / "returncode").exists():
        assert time.monotonic() < deadline, f"the shared point run did not finish in {timeout_s:.0f} s"
        time.sleep(0.5)
    code = int((folder / "returncode").read_text())
    assert code == 0, f"the shared point run failed ({code}): {(folder / 'stderr.txt').read_text()[-3000:]}"
    return folder / "run"


def copy_run(run: Path, to: Path) -> Path:
    """A writable copy of a run folder (its run lock left out) -> ``to``."""
    shutil.copytree(run, to, ignore=shutil.ignore_patterns(".mwcnp-run.lock"))
    return to


def _build(folder: Path) -> None:
    out = folder / "run"
    with open(folder / "stdout.txt", "w") as stdout, open(folder / "stderr.txt", "w") as stderr:
        code = subprocess.call(
            [sys.executable, "-m", "experiments.point", *TINY_POINT, "--out", str(out)],
            cwd=ROOT,
            env=subprocess_env(),
            stdout=stdout,
            stderr=stderr,
        )
    (folder / "returncode.tmp").write_text(str(code))
    (folder / "returncode.tmp").rename(folder / "returncode")


if __name__ == "__main__":
    _build(Path(sys.argv[1]))
