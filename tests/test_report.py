"""Paired differences in the results record, records of earlier versions, the method registry's
pairs, and the two-run comparison's command line."""

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from subprocess_env import subprocess_env

from experiments.compare import compare
from experiments.point import SPEC as POINT_SPEC
from mwcnp_jax import methods
from mwcnp_jax.checkpoint import read_checkpoint_tree, save_checkpoint
from mwcnp_jax.pipeline import LOGGING_ONLY_FIELDS
from mwcnp_jax.results.migrate import upgrade_results
from mwcnp_jax.results.record import paired_rows
from mwcnp_jax.results.stats import paired_difference
from mwcnp_jax.results.tables import markdown_table, paired_lines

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
    paired = paired_rows(upgrade_results({"metric": "post_update_return", "rows": rows}))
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
    paired = paired_rows(upgrade_results({"metric": "post_update_return", "rows": rows}))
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
    paired = paired_rows(upgrade_results({"metric": "post_update_return", "rows": rows}))[0]
    d = np.array([2.0, 4.0, 1.0])
    half = 4.302652729911275 * d.std(ddof=1) / np.sqrt(3)
    np.testing.assert_allclose(paired["train_seed_ci95"], [d.mean() - half, d.mean() + half])


def test_the_registry_orders_each_kind_of_pair_by_its_baseline():
    assert methods.pairs("paired") == (("MWCNP", "NORML-1"), ("MWCNP", "ORACLE"))
    assert methods.pairs("from_data") == (("DATA", "PRE"), ("ORACLE", "OFFSET"))
    assert methods.drawn({"ORACLE", "PRE", "MWCNP"}) == ["PRE", "MWCNP", "ORACLE"]
    with pytest.raises(ValueError, match="exactly one of batch and policy"):
        methods.Method("NONE", methods.Style("k", "o", 0))


@pytest.mark.parametrize("path", sorted(ROOT.glob("results/**/results.json")), ids=lambda p: p.parent.name)
def test_every_committed_record_reads_in_the_current_shape(path):
    """A record of any earlier version, upgraded, has every key the readers use: its table is
    written from it, and what the record holds is left as it is."""
    from experiments.report import experiment_spec

    record = json.loads(path.read_text())
    upgraded = upgrade_results(record)
    assert {"paired", "physics", "convergence", "episode_length_per_task"} <= upgraded.keys()
    assert all("per_train_seed_mean" in row and "diverged_steps" in row for row in upgraded["rows"])
    assert upgrade_results(upgraded) == upgraded
    assert all(upgraded[k] == v for k, v in record.items() if k != "rows")  # nothing written is changed
    assert all(u.items() >= r.items() for r, u in zip(record["rows"], upgraded["rows"], strict=True))
    assert markdown_table(upgraded, experiment_spec(record["env"])).startswith(f"# {record['env']}: ")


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


@pytest.mark.slow
def test_compare_refuses_runs_on_other_tasks_and_missing_results(tmp_path):
    a = _write_run(tmp_path / "a", [1.0, 2.0, 3.0])
    other = _write_run(tmp_path / "other", [1.0, 2.0, 3.0], task_ids=(5, 6, 7))
    for runs, message in [
        ((a, other), "no target task in common"),
        ((a, tmp_path / "missing"), "does not exist"),
    ]:
        result = _compare(*runs)
        assert result.returncode == 1 and message in result.stderr and "Traceback" not in result.stderr


def _write_unfinished_run(
    folder: Path, returns: dict[str, np.ndarray], first_task: int, per_batch: int
) -> Path:
    """A point run stopped during its evaluation: ``config.json`` and batches of ``per_batch``
    target tasks from ``first_task`` of the methods' ``returns [seeds, tasks, eval_seeds]``, as
    the evaluation (``mwcnp_jax.experiment.evaluate.evaluate``) stores them, and one batch left over from an earlier eval config."""
    config = {"env": {"name": "point"}, "eval": {"n_seeds": 2}, "diagnostics_every": 10}
    (folder / "evaluation").mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(config))
    identity = {k: v for k, v in config.items() if k not in LOGGING_ONLY_FIELDS}
    n_tasks = next(iter(returns.values())).shape[1]
    for start in range(0, n_tasks, per_batch):
        ids = list(range(first_task + start, first_task + min(start + per_batch, n_tasks)))
        part = {m: r[:, start : start + len(ids)] for m, r in returns.items()}
        meta = {
            "identity": identity,
            "setting": "1-rollout",
            "task_ids": ids,
            "size": per_batch,
            "models": "m",
        }
        save_checkpoint(folder / "evaluation" / f"1-rollout_tasks_{start}.ckpt", {"returns": part}, meta)
    stale = {**meta, "identity": {**identity, "eval": {"n_seeds": 1}}, "task_ids": [99]}
    save_checkpoint(folder / "evaluation" / "1-rollout_tasks_stale.ckpt", {"returns": part}, stale)
    return folder


def test_compare_pairs_an_unfinished_evaluation_on_the_tasks_it_stored(tmp_path):
    """Tasks 1-4 stored in two batches (per task: the mean over seeds and evaluation seeds, as the
    loss, point's metric) against a finished run of tasks 0-4; the stale batch is left out."""
    rng = np.random.default_rng(0)
    returns = {m: rng.normal(size=(2, 4, 3)).astype(np.float32) for m in ("MWCNP", "NORML-1", "PRE")}
    b = _write_unfinished_run(tmp_path / "b", returns, first_task=1, per_batch=2)
    loss = {m: -r.mean((0, 2)) for m, r in returns.items()}
    rows = [{"setting": "1-rollout", "method": m, "per_task": [0.0, *map(float, v)]} for m, v in loss.items()]
    a = tmp_path / "a"
    a.mkdir()
    record = {"metric": POINT_SPEC.metric, "rows": rows, "target_task_ids": [0, 1, 2, 3, 4]}
    (a / "results.json").write_text(json.dumps(record))
    lines = compare(a, b)
    assert lines[0].endswith("(unfinished: 4 target tasks evaluated so far); 4 target tasks in common")
    same = re.compile(r"1-rollout (MWCNP|NORML-1|PRE): B - A [+-]0\.00 \[[+-]0\.00, [+-]0\.00\]")
    assert sum(bool(same.match(line)) for line in lines) == 3, lines  # float32 sums in other orders
    assert not any("B - A" in line and "ORACLE" in line for line in lines)
    d = loss["MWCNP"] - loss["NORML-1"]
    for name in "AB":
        line = next(x for x in lines if x.startswith(f"1-rollout {name}: MWCNP - NORML-1"))
        assert f"{d.mean():+.2f}" in line and f"better on {100 * np.mean(d < 0):.0f}% of tasks" in line
    seed_d = -(returns["MWCNP"] - returns["NORML-1"]).mean((1, 2))  # only B's seeds cover these tasks
    half = stats.t.ppf(0.975, 1) * seed_d.std(ddof=1) / np.sqrt(2)
    b_line = next(x for x in lines if x.startswith("1-rollout B: MWCNP - NORML-1"))
    assert f"(over training seeds [{seed_d.mean() - half:+.2f}, {seed_d.mean() + half:+.2f}])" in b_line
    assert "over training seeds" not in next(x for x in lines if x.startswith("1-rollout A: MWCNP - NORML-1"))


def test_compare_refuses_an_unfinished_run_it_cannot_read(tmp_path, capsys):
    from experiments.compare import main

    returns = {"MWCNP": np.zeros((2, 2, 3), np.float32)}
    run = _write_unfinished_run(tmp_path / "run", returns, first_task=0, per_batch=2)
    config = (run / "config.json").read_text()
    other_models = _write_unfinished_run(tmp_path / "other_models", returns, first_task=0, per_batch=2)
    batch = other_models / "evaluation" / "1-rollout_tasks_0.ckpt"
    tree, meta = read_checkpoint_tree(batch)
    save_checkpoint(
        batch.with_name("1-rollout_tasks_2.ckpt"), tree, {**meta, "task_ids": [2, 3], "models": "n"}
    )
    for folder, new_config, message in [
        (
            run,
            {"env": {"name": "point"}, "eval": {"n_seeds": 5}},
            "holds no evaluation batch computed for its config.json",
        ),
        (run, {"env": {"name": "pendulum"}}, "$.env.name is 'pendulum', not one of point, cartpole, walker"),
        (other_models, None, "its evaluation batches were computed with 2 sets of trained models"),
    ]:
        (folder / "config.json").write_text(config if new_config is None else json.dumps(new_config))
        with pytest.raises(SystemExit) as exit_:
            main([str(folder), str(folder)])
        err = capsys.readouterr().err
        assert exit_.value.code == 1 and err.strip().endswith(message) and "Traceback" not in err, err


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
