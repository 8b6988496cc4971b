"""One writer per run folder, only a run's own files deleted, no run without a device, and error
lines that end stderr on a line of their own."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from subprocess_env import subprocess_env
from tqdm import tqdm

from experiments import point
from experiments.cli import run_main
from mwcnp_jax.experiment.chunks import NumericalFaultError, run_chunks
from mwcnp_jax.run_folder import (
    LOCK,
    MARKER,
    MARKER_RECORD,
    RUN_ENTRIES,
    RunFolderError,
    claim_run_folder,
    clear_run,
    mark_run_folder,
)

ROOT = Path(__file__).parents[1]
TINY = [
    "--preset",
    "quick",
    "--norml.n-iterations",
    "100",
    "--cnp.n-steps",
    "300",
    "--cnp.steps-per-chunk",
    "300",
    "--eval.n-seeds",
    "1",
    "--eval.n-eval-rollouts",
    "2",
]


def run_cli(capsys, argv):
    with pytest.raises(SystemExit) as exit_:
        point.main(argv)
    return exit_.value.code, capsys.readouterr().err.strip().splitlines()


def finished_run_folder(out: Path) -> Path:
    out.mkdir(parents=True)
    mark_run_folder(out)
    (out / "results.json").write_text('{"rows": []}')
    return out


@pytest.fixture
def lock_holder():
    """Start a process (not this one) that holds a folder's lock until killed -> its Popen."""
    procs = []

    def hold(out: Path, record_pid: bool = True) -> subprocess.Popen:
        code = (
            "import fcntl, os, sys, time; f = open(sys.argv[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX); "
            "sys.argv[2] == 'record' and (f.truncate(0), f.write(f'{os.getpid()}\\n'), f.flush()); "
            "print('locked', flush=True); time.sleep(600)"
        )
        proc = subprocess.Popen(
            [sys.executable, "-c", code, str(out / LOCK), "record" if record_pid else "no"],
            stdout=subprocess.PIPE,
            text=True,
        )
        procs.append(proc)
        assert proc.stdout.readline().strip() == "locked"
        return proc

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_second_writer_is_refused_naming_the_holder(capsys, tmp_path, lock_holder, overwrite):
    out = finished_run_folder(tmp_path / "run")
    (out / "results.json").unlink()  # a partial run: without the lock a second run would resume it
    (out / "checkpoints").mkdir()
    (out / "checkpoints" / "meta.ckpt").write_bytes(b"the other run's")
    holder = lock_holder(out)
    code, err = run_cli(capsys, [*TINY, "--out", str(out), *(["--overwrite"] if overwrite else [])])
    assert code == 1 and len(err) == 1, err
    assert "in use by another run" in err[0] and f"PID {holder.pid}" in err[0], err
    assert (out / "checkpoints" / "meta.ckpt").read_bytes() == b"the other run's"
    assert not (out / "config.json").exists()


def test_the_refusal_names_the_live_holder_not_a_killed_one(tmp_path, lock_holder):
    """A run killed by SIGKILL left its PID in the lock file; the run that holds the folder now
    has not written its own yet (it writes it once its checks pass): the refusal names it."""
    out = finished_run_folder(tmp_path / "run")
    killed = lock_holder(out)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    live = lock_holder(out, record_pid=False)
    assert (out / LOCK).read_text().strip() == str(killed.pid)
    with pytest.raises(RunFolderError, match=f"in use by another run .PID {live.pid}."):
        claim_run_folder(out)
    assert (out / LOCK).read_text().strip() == str(killed.pid)  # the refusal wrote nothing


def test_a_refused_claim_leaves_the_lock_file_as_it_was(capsys, tmp_path):
    out = finished_run_folder(tmp_path / "run")
    (out / LOCK).write_text("12345\n")  # the finished run's, which has ended
    code, err = run_cli(capsys, [*TINY, "--out", str(out)])
    assert code == 1 and "already holds a finished run" in err[-1]
    assert (out / LOCK).read_text() == "12345\n"


def test_the_lock_dies_with_its_process(tmp_path, lock_holder):
    out = finished_run_folder(tmp_path / "run")
    holder = lock_holder(out)
    with pytest.raises(RunFolderError, match=f"PID {holder.pid}"):
        claim_run_folder(out)
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    with claim_run_folder(out), pytest.raises(RunFolderError, match=f"PID {os.getpid()}"):
        claim_run_folder(out)  # no stale lock: the folder is free again, and held by this process now
    claim_run_folder(out).release()


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_folder_that_holds_no_run_is_left_alone(capsys, tmp_path, overwrite):
    out = tmp_path / "mine"
    (out / "logs").mkdir(parents=True)  # named like a run's, but no run wrote them
    (out / "logs" / "notes.txt").write_text("keep")
    (out / "config.json").write_text("{}")
    code, err = run_cli(capsys, [*TINY, "--out", str(out), *(["--overwrite"] if overwrite else [])])
    assert code == 1 and len(err) == 1 and "holds files that no run wrote" in err[0], err
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "logs"]
    assert (out / "logs" / "notes.txt").read_text() == "keep"


def test_overwrite_deletes_only_what_a_run_wrote(tmp_path):
    out = finished_run_folder(tmp_path / "run")
    for name in RUN_ENTRIES:
        (out / name).mkdir() if "." not in name else (out / name).write_text("{}")
    (out / "notes.txt").write_text("mine")
    with claim_run_folder(out):
        clear_run(out)
    assert sorted(p.name for p in out.iterdir()) == sorted([MARKER, LOCK, "notes.txt"])


@pytest.mark.parametrize("state", ["new", "empty", "lock_only"])
def test_a_new_or_empty_folder_becomes_a_run_folder(tmp_path, state):
    out = tmp_path / "run"
    if state != "new":
        out.mkdir()
    if state == "lock_only":  # a run killed between taking the lock and writing its marker
        (out / LOCK).write_text("123\n")
    with claim_run_folder(out):
        assert json.loads((out / MARKER).read_text()) == MARKER_RECORD


@pytest.mark.parametrize("out", ["", ".", "..", "/", " runs"])
def test_an_empty_or_ambiguous_output_path_is_refused(capsys, tmp_path, monkeypatch, out):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    code, err = run_cli(capsys, [*TINY, "--out", out])
    assert code == 1 and len(err) == 1 and err[0].startswith("error: output path"), err
    assert list(work.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["work"]


@pytest.mark.parametrize(
    "platforms",
    [
        pytest.param("tpu", marks=pytest.mark.slow),
        pytest.param("nosuchplatform", marks=pytest.mark.slow),
        "cuda",
    ],
)
def test_a_missing_or_unknown_accelerator_writes_nothing(tmp_path, platforms):
    out = tmp_path / "run"
    env = subprocess_env(JAX_PLATFORMS=platforms)
    result = subprocess.run(
        [sys.executable, "-m", "experiments.point", *TINY, "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    err = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(err) == 1, result.stderr[-2000:]
    assert err[0].startswith(f"error: no usable JAX device (JAX_PLATFORMS={platforms})"), err
    assert not out.exists()


def _failing_stage(tmp_path, fault: BaseException):
    """A pipeline stage whose second chunk raises ``fault`` while its progress bar is drawn."""

    def run_chunk(state, chunk):
        if chunk == 1:
            raise fault
        return state, {"x": 0}, [{"loss": 1.0}]

    run_chunks(
        run_chunk,
        0,
        range(0, 3),
        label="meta-train",
        unit="it",
        units_per_chunk=10,
        postfix=lambda row: {"loss": row["loss"]},
    )


def _bar_left_open(tmp_path, fault):
    bar = tqdm(total=10, desc="someone's bar")
    bar.update(3)
    raise fault


@pytest.mark.parametrize("where", [_failing_stage, _bar_left_open])
@pytest.mark.parametrize(
    "fault, status", [(NumericalFaultError("gradients went bad"), 1), (KeyboardInterrupt(), 130)]
)
def test_an_error_during_a_progress_bar_is_the_last_line_on_its_own(capsys, tmp_path, where, fault, status):
    cfg = point.PRESETS["quick"]
    with pytest.raises(SystemExit) as exit_:
        run_main(cfg, lambda: where(tmp_path, fault))
    err = capsys.readouterr().err
    assert exit_.value.code == status
    lines = err.rstrip("\n").split("\n")
    assert lines[-1].startswith("error: ") and "\r" not in lines[-1], repr(err[-300:])
    assert len(lines) >= 2 and "%" in lines[-2], repr(err[-300:])  # the bar drew, then ended its line
    assert not tqdm._instances
