"""The point experiment end to end through its command line.

One finished run (a subprocess, as a user starts it) is shared by the tests here; the cases that
need a process of their own (a kill, the real exit status and stderr) run one, the others call
the same ``main`` in-process.
"""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from shared_run import TINY_POINT
from subprocess_env import subprocess_env

from experiments import point

ROOT = Path(__file__).parents[1]
TINY = TINY_POINT  # the shared run's arguments (tests/shared_run.py)


def run_in_process(capsys, argv) -> tuple[int, str]:
    """``point.main(argv)`` in this process -> (exit status, stderr)."""
    try:
        point.main(argv)
        code = 0
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err


def run_point(args, **kwargs):
    env = subprocess_env()
    return subprocess.run(
        [sys.executable, "-m", "experiments.point", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        **kwargs,
    )


@pytest.fixture(scope="module")
def finished_run(point_run):
    """The shared tiny run (conftest.point_run), built by a subprocess as a user starts it."""
    return point_run


def test_a_run_reports_its_table_folder_and_provenance(finished_run):
    printed = (finished_run.parent / "stdout.txt").read_text()
    assert "| MWCNP |" in printed and (finished_run / "results.md").read_text().strip() in printed
    assert printed.strip().endswith(f"Results, figures and logs in {finished_run.resolve()}")
    origin = json.loads((finished_run / "results.json").read_text())["provenance"]
    assert origin["command"] == f"python -m experiments.point {' '.join(TINY)} --out {finished_run}"
    assert origin["versions"]["jax"] == jax.__version__ and origin["versions"]["python"]
    assert origin["devices"]["backend"] == "cpu" and origin["devices"]["n_devices"] >= 1
    git = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if git.returncode == 0:  # a git checkout: the run names its commit, and so does every chunk
        assert origin["git"]["commit"] == git.stdout.strip() and isinstance(origin["git"]["dirty"], bool)
        assert [source["commit"] for source in origin["chunk_sources"]] == [git.stdout.strip()]
        chunks = [
            json.loads(line)
            for name in ("meta_train", "cnp")
            for line in (finished_run / "logs" / f"{name}.jsonl").read_text().splitlines()
        ]
        assert all(row["git"] in origin["chunk_sources"] for row in chunks if "chunk" in row)
    # Every chunk names the device it ran on; the point agent has one engine, so no physics backend.
    record = json.loads((finished_run / "results.json").read_text())
    rows = (finished_run / "logs" / "meta_train.jsonl").read_text().splitlines()
    summaries = [row for row in map(json.loads, rows) if "chunk" in row]
    assert summaries and all(row["device"] == jax.devices()[0].device_kind for row in summaries)
    assert record["physics_backend"] is None and all(row["physics_backend"] is None for row in summaries)


def test_quick_run_writes_the_results_contract(finished_run):
    record = json.loads((finished_run / "results.json").read_text())
    assert record["env"] == "point" and record["metric"] == "post_update_loss"
    methods = {row["method"] for row in record["rows"]}
    assert {"MWCNP", "NORML-1", "ORACLE", "PRE", "OFFSET", "DATA"} <= methods
    for row in record["rows"]:
        assert set(row) >= {
            "setting",
            "method",
            "mean",
            "std",
            "median",
            "n_tasks",
            "n_seeds",
            "per_task",
            "per_task_std",
        }
        assert (
            row["n_tasks"] == 10
            and row["n_seeds"] == 2 * 2  # training seeds x evaluation seeds
            and len(row["per_task"]) == len(row["per_task_std"]) == 10
        )
    for name in (
        "config.json",
        "results.md",
        "logs/run.log",
        "logs/meta_train.jsonl",
        "logs/cnp.jsonl",
        "dataset/seed_0/meta.json",  # one dataset per training seed
        "dataset/seed_1/meta.json",
        "checkpoints/meta.ckpt",
        "checkpoints/cnp.ckpt",
        "figures/per_task_1-rollout.png",
        "figures/paired_differences.png",
        "figures/point_trajectories.png",
        "figures/learning_curve.png",
    ):
        assert (finished_run / name).is_file(), name
    assert not (finished_run / "evaluation").exists()  # its batches are in results.json
    history = [json.loads(line) for line in (finished_run / "logs/meta_train.jsonl").read_text().splitlines()]
    for seed in (0, 1):
        diagnosed = [row["iteration"] for row in history if row.get("seed") == seed]
        assert diagnosed == [0, 10, 20, 30, 39]  # every 10 iterations (the default) and the last
    assert sum("chunk" in row for row in history) == 2 and "step_norm/layer_0" in history[1]
    assert (finished_run / "figures/point_trajectories.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    meta = json.loads((finished_run / "dataset/seed_1/meta.json").read_text())
    assert meta["complete"] and meta["n_batches"] == 40 * 10 and meta["rollouts_per_batch"] == 10


def test_figures_are_redrawn_from_the_stored_results_alone(finished_run, tmp_path, capsys):
    from experiments.report import main as report_main

    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("config.json", "results.json"):  # no dataset, checkpoints or figures
        (copy / name).write_bytes((finished_run / name).read_bytes())
    report_main([str(copy)])
    printed = capsys.readouterr().out
    assert "per_task, paired_differences" in printed
    assert "Paired over the target tasks (1-rollout; " in printed and "MWCNP - ORACLE" in printed
    assert "From data (" in printed and "DATA - PRE" in printed and "ORACLE - OFFSET" in printed
    for name in ("per_task_1-rollout.png", "paired_differences.png"):
        # the same figure as the run drew: the same task parameters (drawn under the run's PRNG)
        assert (copy / "figures" / name).read_bytes() == (finished_run / "figures" / name).read_bytes()
    assert not (copy / "figures/point_trajectories.png").exists()  # needs the rollouts

    with pytest.raises(SystemExit) as exit_:
        report_main([str(tmp_path / "missing")])
    assert exit_.value.code == 1
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and error[0].startswith("error: ") and "config.json" in error[0]


def test_table_of_a_run_recorded_before_a_pair_existed_is_rewritten(finished_run, tmp_path, capsys):
    """``--table``: a run whose record lacks the data pairs gets them in ``results.md`` (the
    table the run itself would write today, and a line saying it was rewritten)."""
    from experiments.report import main as report_main

    copy = tmp_path / "older"
    copy.mkdir()
    (copy / "config.json").write_bytes((finished_run / "config.json").read_bytes())
    record = json.loads((finished_run / "results.json").read_text())
    older = {**record, "paired": [p for p in record["paired"] if p["b"] not in ("PRE", "OFFSET")]}
    assert len(older["paired"]) < len(record["paired"])
    (copy / "results.json").write_text(json.dumps(older))
    (copy / "results.md").write_text("the table as an older version wrote it\n")
    report_main([str(copy), "--table"])
    assert f"wrote {copy / 'results.md'}" in capsys.readouterr().out
    table, note = (copy / "results.md").read_text().rsplit("\n\n", 1)
    assert table + "\n" == (finished_run / "results.md").read_text()
    assert "From data (" in table
    assert note.startswith("Table rewritten from results.json by `python -m experiments.report --table` at ")
    assert json.loads((copy / "results.json").read_text()) == older  # the record is left as written


def test_table_of_a_read_only_run_folder_is_refused_in_one_line(finished_run, tmp_path, capsys, monkeypatch):
    from experiments.report import main as report_main
    from mwcnp_jax.results import figures

    copy = tmp_path / "read_only"
    copy.mkdir()
    for name in ("config.json", "results.json"):
        (copy / name).write_bytes((finished_run / name).read_bytes())
    copy.chmod(0o555)
    if os.geteuid() == 0:  # root writes into a read-only folder: its figure writer fails as the user's would

        def denied(env, spec, evaluations, record, folder):
            raise PermissionError(errno.EACCES, "Permission denied", str(folder))

        monkeypatch.setattr(figures, "write_figures", denied)
    try:
        with pytest.raises(SystemExit) as exit_:
            report_main([str(copy), "--table"])
    finally:
        copy.chmod(0o755)
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 1 and len(err) == 1, err
    assert err[0].startswith(f"error: {copy}: cannot write ") and "Permission denied" in err[0], err
    assert sorted(p.name for p in copy.iterdir()) == ["config.json", "results.json"]


def folder_bytes(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (hidden ones too) by its relative path -> its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_finished_run_folder_is_byte_identical_after_every_refused_command(finished_run, tmp_path, capsys):
    from experiments.compare import main as compare_main

    before = folder_bytes(finished_run)
    assert ".mwcnp-run.lock" in before and "checkpoints/meta.ckpt" in before
    refused = [
        (point.main, [*TINY, "--out", str(finished_run)], "already holds a finished run"),
        (point.main, [*TINY, "--seed", "5", "--out", str(finished_run)], "already holds a finished run"),
        (point.main, [*TINY, "--bogus", "--out", str(finished_run)], "Unrecognized options"),
        (
            point.main,
            [*TINY, "--out", str(finished_run), "--reuse-training-from", str(finished_run), "--overwrite"],
            "must name another folder than --out",
        ),
        (
            point.main,
            [
                *TINY,
                "--out",
                str(finished_run),
                "--reuse-training-from",
                str(tmp_path / "none"),
                "--overwrite",
            ],
            "does not exist",
        ),
        (compare_main, [str(finished_run), str(tmp_path / "none")], "does not exist"),
    ]
    for main, argv, message in refused:
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_.value.code != 0 and message in err[-1], (argv, err)
        assert folder_bytes(finished_run) == before, argv
    holder = subprocess.Popen(  # another run holds the folder: --overwrite is refused too
        [sys.executable, "-c", LOCK_AND_WAIT, str(finished_run / ".mwcnp-run.lock")],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        code, err = run_in_process(capsys, [*TINY, "--out", str(finished_run), "--overwrite"])
        assert code == 1 and f"in use by another run (PID {holder.pid})" in err, err
    finally:
        holder.kill()
        holder.wait()
    assert folder_bytes(finished_run) == before


LOCK_AND_WAIT = (
    "import fcntl, sys, time; f = open(sys.argv[1], 'a'); fcntl.flock(f, fcntl.LOCK_EX); "
    "print('locked', flush=True); time.sleep(600)"
)


def test_figures_are_redrawn_against_the_tasks_the_run_drew(tmp_path, monkeypatch):
    """A Walker's task set is drawn from ``PRNGKey(task_seed)``, so it depends on the run's PRNG
    (``rbg`` here, not the process's ``threefry``): the redraw rebuilds the tasks under it."""
    from experiments.cli import default_prng
    from experiments.report import experiment_spec, read_finished, redraw
    from mwcnp_jax.envs import make
    from mwcnp_jax.results import figures

    env = make("walker", num_target_tasks=3)
    ids = list(env.target_task_ids)
    run = tmp_path / "run"
    run.mkdir()
    # obs_dim: a fixed fact of the env that older versions wrote into config.json; it is left out
    walker = {"name": "walker", "num_target_tasks": 3, "obs_dim": 17}
    (run / "config.json").write_text(json.dumps({"env": walker, "prng_impl": "rbg"}))
    row = {"setting": "1-rollout", "method": "MWCNP", "per_task": [0.0] * len(ids)}
    record = {"env": "walker", "metric": "post_update_return", "rows": [row], "target_task_ids": ids}
    (run / "results.json").write_text(json.dumps(record))
    drawn_against = []

    def spy(env, spec, evaluations, record, folder):
        drawn_against.append(figures.task_parameters(env, record)[0])
        return []

    monkeypatch.setattr(figures, "write_figures", spy)
    saved_env, prng_impl, saved_record = read_finished(run)
    assert prng_impl == "rbg" and saved_env == env
    redraw(run, saved_env, experiment_spec(saved_env.name), prng_impl, saved_record)
    with default_prng("rbg"):
        run_tasks = figures.task_parameters(env, record)[0]
    assert not np.allclose(run_tasks, figures.task_parameters(env, record)[0])  # the PRNG matters
    np.testing.assert_array_equal(drawn_against[0], run_tasks)


def test_finished_run_is_refused_without_overwrite(finished_run):
    before = (finished_run / "results.json").read_bytes()
    result = run_point([*TINY, "--out", str(finished_run)])
    assert result.returncode == 1
    assert result.stderr.strip().splitlines()[-1].startswith("error: output folder")
    assert "Traceback" not in result.stderr
    assert (finished_run / "results.json").read_bytes() == before


@pytest.mark.slow
def test_killed_run_resumes_to_the_same_results(finished_run, tmp_path):
    out = tmp_path / "killed"
    env = subprocess_env()
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.point", *TINY, "--out", str(out)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    checkpoint = out / "checkpoints" / "meta.ckpt"
    deadline = time.time() + 240
    while not checkpoint.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert checkpoint.exists(), "the run never wrote its first checkpoint"
    assert not (out / "results.json").exists()
    result = run_point([*TINY, "--out", str(out)])
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resuming" in (out / "logs" / "run.log").read_text()
    rows = lambda p: json.loads((p / "results.json").read_text())["rows"]
    assert rows(out) == rows(finished_run)


@pytest.mark.slow
def test_interrupted_evaluation_resumes_from_its_stored_batches(capsys, finished_run, tmp_path, monkeypatch):
    """Interrupted after the evaluation, a run keeps its evaluated batches in ``evaluation/``;
    run again, it loads them, reports what the finished run reported, and removes them."""
    from mwcnp_jax import report

    def interrupt(*args):
        raise KeyboardInterrupt

    out = tmp_path / "interrupted"
    argv = [*TINY, "--out", str(out), "--reuse-training-from", str(finished_run)]
    with monkeypatch.context() as patch:
        patch.setattr(report, "results_record", interrupt)  # the stage right after the evaluation
        code, _ = run_in_process(capsys, argv)
    assert code == 130 and not (out / "results.json").exists()
    stored = sorted((out / "evaluation").iterdir())
    assert stored and all(path.suffix == ".ckpt" for path in stored)
    code, err = run_in_process(capsys, argv)
    assert code == 0, err[-3000:]
    assert f"{len(stored)} of {len(stored)} batches loaded" in (out / "logs" / "run.log").read_text()
    # The bar starts at the loaded count, so that its rate and time left count computed batches only.
    assert f"| {len(stored)}/{len(stored)} [" in err and f"| 0/{len(stored)} [" not in err
    rows = lambda p: json.loads((p / "results.json").read_text())["rows"]
    assert rows(out) == rows(finished_run) and not (out / "evaluation").exists()
    # Every batch was computed by the first process (the second loaded them all): their seconds
    # and their source are the record's.
    record = json.loads((out / "results.json").read_text())
    assert record["stage_seconds"]["evaluate_batches"] > 0
    (source,) = record["provenance"]["evaluation_sources"]
    assert source == {"git": record["provenance"]["git"], "device": jax.devices()[0].device_kind}


@pytest.mark.slow
def test_evaluation_split_into_shares_finishes_with_the_results_of_one_process(
    capsys, finished_run, tmp_path
):
    """Two shares of an evaluation-only run, each in a folder of its own, store alternate batches
    and stop; with the second's batches copied into the first's folder, the run finishes there
    with the results of the evaluation computed in one process."""
    base = [*TINY, "--reuse-training-from", str(finished_run), "--eval.tasks-per-batch", "4"]  # 3 batches
    one_process = tmp_path / "one_process"
    code, err = run_in_process(capsys, [*base, "--out", str(one_process)])
    assert code == 0, err[-3000:]
    folders = [tmp_path / "share0", tmp_path / "share1"]
    for k, out in enumerate(folders):
        code, err = run_in_process(capsys, [*base, "--out", str(out), "--eval-share", str(k), "2"])
        assert code == 0, err[-3000:]
        assert f"stopped: share {k} of 2" in err and not (out / "results.json").exists()
    stored = [sorted(p.name for p in (out / "evaluation").glob("*.ckpt")) for out in folders]
    # One setting, so the plan is the batches in task order: share K took those at K modulo 2.
    first_task = lambda name: int(name.rsplit("_tasks_", 1)[1].split("-")[0])
    in_plan_order = sorted(stored[0] + stored[1], key=first_task)
    assert len(in_plan_order) == 3 and len(set(in_plan_order)) == 3
    assert stored == [sorted(in_plan_order[0::2]), sorted(in_plan_order[1::2])]
    for name in stored[1]:
        shutil.copy(folders[1] / "evaluation" / name, folders[0] / "evaluation")
    code, err = run_in_process(capsys, [*base, "--out", str(folders[0])])
    assert code == 0, err[-3000:]
    n = len(stored[0]) + len(stored[1])
    assert f"{n} of {n} batches loaded" in (folders[0] / "logs" / "run.log").read_text()
    rows = lambda p: json.loads((p / "results.json").read_text())["rows"]
    assert rows(folders[0]) == rows(one_process)


@pytest.mark.slow
def test_evaluation_only_run_reuses_the_trained_models(capsys, finished_run, tmp_path):
    out = tmp_path / "mean_imagination"
    code, err = run_in_process(
        capsys,
        [
            *TINY,
            "--out",
            str(out),
            "--reuse-training-from",
            str(finished_run),
            "--eval.imagination-noise",
            "0",
            "--diagnostics-every",
            "5",
        ],
    )
    assert code == 0, err[-3000:]
    per_task = lambda p: {
        row["method"]: row["per_task"] for row in json.loads((p / "results.json").read_text())["rows"]
    }
    trained, reused = per_task(finished_run), per_task(out)
    for method in ("PRE", "NORML-1", "ORACLE", "OFFSET", "DATA"):  # same models, same evaluation keys
        assert reused[method] == trained[method], method
    assert reused["MWCNP"] != trained["MWCNP"]  # imagined with the mean instead of samples
    assert not (out / "dataset").exists() and not (out / "checkpoints").exists()
    assert (out / "figures/learning_curve.png").is_file()  # from the training run's history
    assert "load_trained" in json.loads((out / "results.json").read_text())["stage_seconds"]
    assert json.loads((out / "config.json").read_text())["reuse_training_from"] == str(finished_run)


def test_evaluation_only_run_into_its_own_source_is_refused_and_deletes_nothing(capsys, finished_run):
    before = (finished_run / "results.json").read_bytes()
    code, err = run_in_process(
        capsys, [*TINY, "--out", str(finished_run), "--reuse-training-from", str(finished_run), "--overwrite"]
    )
    assert code == 1 and "must name another folder than --out" in err
    assert (finished_run / "results.json").read_bytes() == before
    assert (finished_run / "checkpoints" / "meta.ckpt").is_file() and (finished_run / "dataset").is_dir()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--cnp.n-steps", "50"], "cnp.n_steps differ"),
        (["--seeds", "3"], "seeds differ"),
    ],
)
def test_evaluation_only_run_refuses_another_training_config(capsys, finished_run, tmp_path, args, message):
    out = tmp_path / "other"
    code, err = run_in_process(
        capsys, [*TINY, "--out", str(out), "--reuse-training-from", str(finished_run), *args]
    )
    assert code == 1
    assert len(err.strip().splitlines()) == 1 and message in err
    assert not out.exists()


def test_bad_input_ends_the_process_with_one_line_error(tmp_path):
    """The real process's exit status and stderr; every other bad input is checked in-process
    (tests/test_reliability.py)."""
    result = run_point([*TINY, "--out", str(tmp_path / "bad"), "--preset", "nope"])
    assert result.returncode != 0
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "unknown preset 'nope'" in last and "Traceback" not in result.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    "experiment, args, settings",
    [
        ("walker", [], {"1-rollout"}),
        (
            "cartpole",
            [
                "--norml.n-iterations",
                "20",
                "--meta-chunk-iterations",
                "20",
                "--env.horizon",
                "100",
                "--cnp.n-steps",
                "100",
                "--cnp.steps-per-chunk",
                "100",
                "--eval.n-seeds",
                "1",
            ],
            {"5-tuples", "50-tuples"},
        ),
    ],
)
def test_other_quick_presets_run_on_the_cpu(tmp_path, experiment, args, settings):
    env = subprocess_env()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments",
            experiment,
            "--preset",
            "quick",
            *args,
            "--out",
            str(tmp_path / "run"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    record = json.loads((tmp_path / "run" / "results.json").read_text())
    assert record["env"] == experiment and record["metric"] == "post_update_return"
    assert {row["setting"] for row in record["rows"]} == settings
    assert all(np.isfinite(row["mean"]) for row in record["rows"])
    assert list((tmp_path / "run" / "figures").glob("*.png"))
    if experiment == "walker":
        # "auto" resolved on this CPU, recorded for the evaluation and each chunk
        assert record["physics_backend"] == "mujoco"
        rows = map(json.loads, (tmp_path / "run" / "logs" / "meta_train.jsonl").read_text().splitlines())
        assert {row["physics_backend"] for row in rows if "chunk" in row} == {"mujoco"}
        # the imagination diagnostics read the finished run
        result = subprocess.run(
            [
                sys.executable,
                "-m",
                "experiments.walker_imagination",
                str(tmp_path / "run"),
                "--tasks",
                "2",
                "--rollouts",
                "2",
                "--",
                "--preset",
                "quick",
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=env,
        )
        assert result.returncode == 0, result.stderr[-3000:]
        ends = [line for line in result.stdout.splitlines() if "episodes ended by" in line]
        counts = [
            sum(int(part.rsplit(" ", 1)[1]) for part in line.split(": ", 1)[1].split(", ")) for line in ends
        ]
        assert counts == [4, 2]  # 2 tasks x (2 real, 1 imagined) rollouts, each with one cause
        changed = [
            sys.executable,
            "-m",
            "experiments.walker_imagination",
            str(tmp_path / "run"),
            "--tasks",
            "1",
        ]
        result = subprocess.run(
            [*changed, "--", "--env.horizon", "31"], capture_output=True, text=True, cwd=ROOT, env=env
        )
        assert result.returncode == 1 and "env.horizon" in result.stderr  # only eval.* may change


def test_evaluation_only_run_may_change_the_physics_engine_and_nothing_trained():
    from mwcnp_jax.pipeline import training_differences

    saved = {"env.backend": "warp", "env.warp_max_worlds": 16384, "env.horizon": 1000, "seed": 0}
    on_native = {**saved, "env.backend": "mujoco", "env.warp_max_worlds": 0}
    assert training_differences(saved, on_native) == []
    retrained = {**on_native, "env.horizon": 200, "seed": 1}
    assert training_differences(saved, retrained) == ["env.horizon", "seed"]
    # resuming a partial run: its chunks continue only on the engine that trained them
    assert training_differences(saved, on_native, may_differ=()) == ["env.backend", "env.warp_max_worlds"]
    assert training_differences(saved, {k: v for k, v in saved.items() if k != "seed"}) == ["seed"]


def test_evaluation_only_run_accepts_a_run_recorded_before_a_field_existed(finished_run, tmp_path):
    """A training field missing from the saved config counts as its default (what that run used)."""
    import dataclasses
    import shutil

    from experiments.cli import parse_config
    from experiments.point import PRESETS
    from mwcnp_jax.pipeline import RunFolderError, load_trained

    old = tmp_path / "old"
    shutil.copytree(finished_run / "checkpoints", old / "checkpoints")
    record = json.loads((finished_run / "config.json").read_text())
    del record["norml"]["sampler"]
    (old / "config.json").write_text(json.dumps(record))
    cfg = parse_config(PRESETS, [*TINY, "--out", str(tmp_path / "new")], prog="test")
    meta_params, _, _, _ = load_trained(old, cfg, (0, 1))
    assert meta_params.policy is not None
    windowed = dataclasses.replace(cfg, norml=dataclasses.replace(cfg.norml, sampler="window"))
    with pytest.raises(RunFolderError, match="norml.sampler"):
        load_trained(old, windowed, (0, 1))


def test_readme_load_run_example(finished_run, capsys):
    from test_readme_example import readme_example

    code = readme_example("load_run")
    assert '"runs/point"' in code
    exec(compile(code.replace('"runs/point"', repr(str(finished_run))), "docs/quickstart.md", "exec"), {})
    assert capsys.readouterr().out.strip() == "(2,)"


def test_load_run_gives_jittable_pieces_of_a_finished_run(finished_run):
    from mwcnp_jax import load_run
    from mwcnp_jax.norml import make_networks
    from mwcnp_jax.rollout import real_rollout

    run = load_run(finished_run)
    assert run.env.name == "point" and run.config["norml"]["n_iterations"] == 40
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)
    params, model = first(run.meta_params), first(run.cnp_model)
    task = first(run.env.task_params(jax.numpy.arange(1)))
    act = make_networks(run.env, run.norml).act_fn(params.policy)
    rollout = jax.jit(lambda key: real_rollout(run.env, task, act, key))(jax.random.PRNGKey(0))
    latent = jax.jit(run.cnp.latent)(model, mw_as_context(rollout))
    mean, std = jax.jit(run.cnp.predict)(model, latent, rollout.obs, rollout.action)
    assert mean.shape == rollout.next_obs.shape and bool(np.all(std > 0))
    np.testing.assert_array_equal(run.normalizer.obs_mean[0], model.normalizer.obs_mean)  # [seeds] axis
    assert not np.allclose(run.normalizer.obs_mean, 0)  # the fitted statistics, not the identity template


def mw_as_context(rollout):
    from mwcnp_jax.adapt import as_context

    return as_context(jax.tree_util.tree_map(lambda x: x[None], rollout))


def test_a_finished_run_is_reopened_with_its_own_config(finished_run):
    """The tools that evaluate a finished run (render, walker_imagination) start from its
    config.json, not from a preset it may not have used."""
    from experiments.cli import run_config
    from mwcnp_jax.experiment.record import config_record, training_fields

    recorded = json.loads((finished_run / "config.json").read_text())
    cfg = run_config(point.PRESETS, finished_run, ["--eval.n-seeds", "1"], prog="test")
    assert cfg.eval.n_seeds == 1
    assert training_fields(config_record(cfg)) == training_fields(recorded)
    preset = run_config(point.PRESETS, finished_run, ["--preset", "paper"], prog="test")
    assert training_fields(config_record(preset)) != training_fields(recorded)  # TINY differs from paper


@pytest.mark.slow
def test_cnp_precision_trains_both_dtypes_beside_a_finished_run(finished_run, tmp_path):
    """``benchmarks.cnp_precision`` trains on the run's dataset in a scratch folder: both dtypes
    are recorded, and the run folder is left as it was."""
    from benchmarks import cnp_precision

    before = sorted((p.relative_to(finished_run), p.stat().st_mtime_ns) for p in finished_run.rglob("*"))
    cnp_precision.main([str(finished_run), "--steps", "50", "--out", str(tmp_path)])
    (record_path,) = tmp_path.glob("cnp_precision_*.json")
    record = json.loads(record_path.read_text())
    assert [r["compute_dtype"] for r in record["results"]] == ["float32", "bfloat16"]
    assert all(np.isfinite(r["validation_nll"]) and r["history"][-1]["step"] == 50 for r in record["results"])
    assert record["nll_difference_bf16_minus_f32"] != 0.0  # two trainings, not one reported twice
    assert (
        sorted((p.relative_to(finished_run), p.stat().st_mtime_ns) for p in finished_run.rglob("*")) == before
    )


def test_chunk_sources_lists_each_git_state_once_in_order():
    from mwcnp_jax.provenance import sources

    a, b = {"commit": "a", "dirty": False}, {"commit": "b", "dirty": True}
    meta = [{"chunk": 0, "git": a}, {"iteration": 0, "seed": 0}, {"chunk": 1, "git": b}]
    cnp = [{"step": 0, "validation_nll": 1.0}, {"chunk": 0, "git": b}, {"chunk": 1}]  # older rows: no git
    assert sources(meta, cnp) == [a, b] and sources([], []) == []


def test_cnp_precision_refuses_a_folder_without_a_run_in_one_line(tmp_path, capsys):
    from benchmarks import cnp_precision

    with pytest.raises(SystemExit) as exit_:
        cnp_precision.main([str(tmp_path / "missing")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "cannot read the config of run" in err and len(err.splitlines()) == 1
