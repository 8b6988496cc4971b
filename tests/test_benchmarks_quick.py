"""``python -m benchmarks --quick`` runs green: one cheap benchmark by default, the whole quick
suite in the slow step; records go to ``--out`` or, without it, to a git-ignored folder."""

from __future__ import annotations

import importlib
import inspect
import json
import shutil
import subprocess
import sys

import pytest
from subprocess_env import ROOT, subprocess_env

from benchmarks import BENCHMARKS, common


def quick_suite(out, *only: str, timeout: int) -> subprocess.CompletedProcess:
    args = ["--only", *only] if only else []
    return subprocess.run(
        [sys.executable, "-m", "benchmarks", "--quick", "--out", str(out), *args],
        cwd=ROOT,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.slow
def test_the_quick_hallucination_benchmark_runs_and_writes_its_record(tmp_path):
    done = quick_suite(tmp_path, "hallucination", timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    record = json.loads((tmp_path / "hallucination_quick_cpu.json").read_text())
    assert record["quick"] and {r["env"] for r in record["cases"]} == {"point", "walker_dims"}


def test_every_registered_benchmark_is_a_module_whose_run_takes_quick_and_out():
    assert len(set(BENCHMARKS)) == len(BENCHMARKS)
    for name in BENCHMARKS:
        run = importlib.import_module(f"benchmarks.{name}").run
        assert list(inspect.signature(run).parameters)[:2] == ["quick", "out"], name


@pytest.mark.slow
def test_the_whole_quick_suite_runs_green(tmp_path):
    done = quick_suite(tmp_path, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert sorted(p.name for p in tmp_path.glob("*.json")) == sorted(
        f"{b}_quick_cpu.json" for b in BENCHMARKS
    )


def test_records_go_to_a_git_ignored_folder_by_default():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    probe = common.DEFAULT_OUT / "probe.json"
    done = subprocess.run(["git", "check-ignore", "-q", str(probe)], cwd=ROOT)
    assert done.returncode == 0, f"{common.DEFAULT_OUT} is not git-ignored"
