"""Paired differences in the results record, and the two-run comparison's command line."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy import stats
from subprocess_env import subprocess_env

from mwcnp_jax.report import paired_difference, paired_lines, paired_rows

ROOT = Path(__file__).parents[1]


def test_paired_difference_is_the_t_interval_of_the_per_task_differences():
    rng = np.random.default_rng(0)
    a = rng.normal(10.0, 3.0, 40)
    b = a - 1.0 + rng.normal(0.0, 0.5, 40)  # a is better by about 1 on most tasks
    paired = paired_difference(a, b, "post_update_return")
    d = a - b
    low, high = stats.ttest_1samp(d, 0.0).confidence_interval(0.95)
    assert np.isclose(paired["mean"], d.mean()) and np.allclose(paired["ci95"], [low, high])
    assert paired["frac_tasks_better"] == np.mean(d > 0) and paired["n_tasks"] == 40
    assert paired_difference(a, b, "post_update_loss")["frac_tasks_better"] == np.mean(
        d < 0
    )  # lower is better


def test_paired_rows_pair_mwcnp_with_norml_and_oracle_per_setting():
    rows = [
        {"setting": s, "method": m, "per_task": [v, v + 1.0]}
        for s in ("5-tuples", "50-tuples")
        for m, v in (("MWCNP", 3.0), ("NORML-1", 1.0), ("ORACLE", 4.0))
    ]
    paired = paired_rows({"metric": "post_update_return", "rows": rows})
    assert [(p["setting"], p["a"], p["b"]) for p in paired] == [
        ("5-tuples", "MWCNP", "NORML-1"),
        ("5-tuples", "MWCNP", "ORACLE"),
        ("50-tuples", "MWCNP", "NORML-1"),
        ("50-tuples", "MWCNP", "ORACLE"),
    ]
    assert [p["mean"] for p in paired[:2]] == [2.0, -1.0] and paired[0]["ci95"] == [2.0, 2.0]
    assert paired[0]["train_seed_ci95"] is None  # no per-seed means recorded


def test_paired_rows_add_how_much_of_the_adaptation_comes_from_data():
    """DATA - PRE and ORACLE - OFFSET follow the methods' pairs, and read as their own line."""
    values = {"MWCNP": 3.0, "NORML-1": 1.0, "ORACLE": 4.0, "PRE": 0.0, "OFFSET": 2.5, "DATA": 0.5}
    rows = [{"setting": "1-rollout", "method": m, "per_task": [v, v + 1.0]} for m, v in values.items()]
    paired = paired_rows({"metric": "post_update_return", "rows": rows})
    assert [(p["a"], p["b"], p["mean"]) for p in paired] == [
        ("MWCNP", "NORML-1", 2.0),
        ("MWCNP", "ORACLE", -1.0),
        ("DATA", "PRE", 0.5),
        ("ORACLE", "OFFSET", 1.5),
    ]
    lines = [line for line in paired_lines(paired) if line]
    assert len(lines) == 2 and lines[0].startswith("Paired over the target tasks (1-rollout")
    assert (
        lines[1].startswith("From data")
        and "DATA - PRE +0.50" in lines[1]
        and "ORACLE - OFFSET +1.50" in lines[1]
    )
    assert "MWCNP" not in lines[1]


def test_paired_rows_give_the_interval_over_training_seeds():
    """Each training seed's mean difference, then the t interval over the seeds."""
    seeds = {"MWCNP": [3.0, 5.0, 4.0], "NORML-1": [1.0, 1.0, 3.0], "ORACLE": [4.0, 4.0, 4.0]}
    rows = [
        {"setting": "5-tuples", "method": m, "per_task": [1.0, 2.0], "per_train_seed_mean": v}
        for m, v in seeds.items()
    ]
    paired = paired_rows({"metric": "post_update_return", "rows": rows})[0]
    d = np.array([2.0, 4.0, 1.0])
    half = 4.302652729911275 * d.std(ddof=1) / np.sqrt(3)
    np.testing.assert_allclose(paired["train_seed_ci95"], [d.mean() - half, d.mean() + half])


def _write_run(folder: Path, mwcnp: list[float], task_ids=(0, 1, 2)) -> Path:
    folder.mkdir()
    rows = [
        {"setting": "1-rollout", "method": "MWCNP", "per_task": mwcnp},
        {"setting": "1-rollout", "method": "NORML-1", "per_task": [1.0, 2.0, 3.0]},
    ]
    record = {"metric": "post_update_return", "rows": rows, "target_task_ids": list(task_ids)}
    (folder / "results.json").write_text(json.dumps(record))
    return folder


def _compare(*runs):
    env = subprocess_env()
    return subprocess.run(
        [sys.executable, "-m", "experiments.compare", *map(str, runs)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
    )


def test_compare_prints_b_minus_a_per_method(tmp_path):
    a = _write_run(tmp_path / "a", [1.0, 2.0, 3.0])
    b = _write_run(tmp_path / "b", [2.0, 3.0, 3.0])
    result = _compare(a, b)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert any(
        line.startswith("1-rollout MWCNP: B - A +0.67") and "better on 67% of tasks" in line for line in lines
    )
    assert any(line.startswith("1-rollout NORML-1: B - A +0.00") for line in lines)


def test_compare_refuses_runs_on_other_tasks_and_missing_results(tmp_path):
    a = _write_run(tmp_path / "a", [1.0, 2.0, 3.0])
    other = _write_run(tmp_path / "other", [1.0, 2.0, 3.0], task_ids=(5, 6, 7))
    for runs, message in [
        ((a, other), "other metrics or target tasks"),
        ((a, tmp_path / "missing"), "does not exist"),
    ]:
        result = _compare(*runs)
        assert result.returncode == 1 and message in result.stderr and "Traceback" not in result.stderr


def test_walker_end_causes_name_the_rule_that_ended_each_rollout():
    from experiments.walker_imagination import end_causes
    from mwcnp_jax.rollout import Transition

    healthy = [1.2, 0.0]  # (height, angle)
    last_obs = {
        "height below range": [0.5, 0.0],
        "height above range": [2.5, 0.0],
        "angle out of range": [1.2, -1.5],
        "termination head": healthy,
        "horizon": healthy,
    }
    next_obs = np.array([[healthy, healthy, last, healthy] for last in last_obs.values()], np.float32)
    done = np.array([[False, False, cause != "horizon", False] for cause in last_obs])
    mask = np.array([[True, True, True, cause == "horizon"] for cause in last_obs])
    zeros = np.zeros(done.shape, np.float32)
    time = np.broadcast_to(np.arange(done.shape[1]), done.shape)
    rollouts = Transition(next_obs, zeros[..., None], zeros, next_obs, done, mask, time)
    assert end_causes(rollouts) == dict.fromkeys(last_obs, 1)
