"""benchmarks.gpu_all on stub steps: the table, the skip of finished steps, the budget (a step
that does not fit is skipped, a resumable one stopped and continued), failures, bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from subprocess_env import ROOT, subprocess_env

from benchmarks import gpu_all
from benchmarks.gpu_all import Step

STUB = """
import json, os, sys, time
out = sys.argv[sys.argv.index("--out") + 1]
os.makedirs(out, exist_ok=True)
kind = sys.argv[1]
if kind == "fail":
    raise SystemExit(1)
if kind == "wait" and os.environ.get("STUB_FINISH") != "1":
    time.sleep(600)
with open(os.path.join(out, "results.json"), "w") as f:
    json.dump({"stage_seconds": {"meta_train": 1.5}}, f)
"""


@pytest.fixture
def stub(tmp_path, monkeypatch):
    (tmp_path / "stub_step.py").write_text(STUB)
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    monkeypatch.setenv("MWCNP_JAX_COMPILATION_CACHE", "0")
    return tmp_path


def steps(*rows: tuple[str, str, float | None, float]) -> tuple[Step, ...]:
    return tuple(
        Step(name, "stub_step", (kind, "--out", "{run}"), estimate_s=estimate, min_slice_s=slice_)
        for name, kind, slice_, estimate in rows
    )


def table(out):
    return json.loads((out / "stub_card" / "table.json").read_text())


def test_steps_run_once_and_the_table_is_written(stub):
    out = stub / "out"
    plan = steps(("a", "ok", None, 1.0), ("b", "ok", 1.0, 1.0))
    assert gpu_all.main(["--out", str(out), "--device", "Stub Card"], plan) == 0
    first = table(out)
    assert [r["status"] for r in first["steps"].values()] == ["done", "done"]
    assert first["device"] == "Stub Card"
    assert first["steps"]["b"]["stage_seconds"] == {"meta_train": 1.5}
    assert (out / "stub_card" / "runs" / "a" / "results.json").exists()
    assert first["steps"]["a"]["host_peak_rss_bytes"] > 0
    markdown = (out / "stub_card" / "table.md").read_text()
    assert "| a |" in markdown and "| b |" in markdown and "Stub Card" in markdown
    # again: nothing runs, the rows stay as they were
    assert gpu_all.main(["--out", str(out), "--device", "Stub Card"], plan) == 0
    assert table(out)["steps"] == first["steps"]
    assert gpu_all.main(["--out", str(out), "--device", "Stub Card", "--only", "b", "--redo"], plan) == 0
    assert len(table(out)["steps"]["b"]["segments"]) == 1


def test_budget_skips_what_does_not_fit_and_stops_a_resumable_step(stub, monkeypatch):
    out = stub / "out"
    plan = steps(("big", "ok", None, 1e6), ("wait", "wait", 0.1, 1e6), ("small", "ok", None, 0.1))
    argv = ["--out", str(out), "--device", "Stub Card", "--grace-s", "5"]
    assert gpu_all.main([*argv, "--budget-s", "12"], plan) == 3
    rows = table(out)["steps"]
    assert "big" not in rows  # never started: its estimate is above the budget
    assert rows["wait"]["status"] == "partial" and rows["wait"]["segments"][0]["stopped"]
    assert "small" not in rows or rows["small"]["status"] == "done"
    monkeypatch.setenv("STUB_FINISH", "1")
    assert gpu_all.main([*argv, "--only", "wait", "small"], plan) == 0
    wait = table(out)["steps"]["wait"]
    assert wait["status"] == "done" and len(wait["segments"]) == 2
    assert wait["wall_s"] == pytest.approx(sum(s["wall_s"] for s in wait["segments"]), abs=0.02)


def test_a_failed_step_is_reported_and_the_rest_run(stub):
    out = stub / "out"
    plan = steps(("bad", "fail", None, 1.0), ("good", "ok", None, 1.0))
    assert gpu_all.main(["--out", str(out), "--device", "Stub Card"], plan) == 1
    rows = table(out)["steps"]
    assert rows["bad"]["status"] == "failed (exit 1)" and rows["good"]["status"] == "done"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--only", "nope", "--out", "x"], "error: unknown step 'nope'; choose from point,"),
        (["--list", "--budget-s", "0"], "error: --budget-s must be positive, got 0"),
        ([], "error: name the output folder: --out DIR"),
    ],
)
def test_bad_input_is_one_line(argv, message):
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.gpu_all", *argv],
        cwd=ROOT,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert done.stderr.strip().startswith(message) and len(done.stderr.strip().splitlines()) == 1


def test_the_step_table_lists_every_default_run():
    names = [s.name for s in gpu_all.STEPS]
    assert len(set(names)) == len(names)
    for expected in ("point", "cartpole_paper_3", "cartpole_paper_5", "walker_h200_5", "walker_paper_3"):
        assert expected in names
    walker = next(s for s in gpu_all.STEPS if s.name == "walker_paper_3")
    assert walker.args[:4] == ("--preset", "paper", "--seeds", "3") and walker.min_slice_s is not None


@pytest.mark.slow
def test_a_tiny_experiment_step_runs_through_the_script(tmp_path):
    tiny = ("--norml.n-iterations", "2", "--meta-chunk-iterations", "1", "--norml.tasks-per-iteration", "2")
    tiny += (
        "--norml.rollouts-per-task",
        "2",
        "--norml.log-rollouts-per-phase",
        "1",
        "--cnp.n-steps",
        "20",
        "--cnp.steps-per-chunk",
        "10",
    )
    plan = (gpu_all.experiment("point_tiny", "point", "quick", 1, estimate_s=60, extra=tiny),)
    assert gpu_all.main(["--out", str(tmp_path), "--device", "cpu"], plan) == 0
    row = json.loads((tmp_path / "cpu" / "table.json").read_text())["steps"]["point_tiny"]
    assert row["status"] == "done" and set(row["stage_seconds"]) >= {"meta_train", "cnp_train", "evaluate"}
    assert (tmp_path / "cpu" / "runs" / "point_tiny" / "results.md").exists()
