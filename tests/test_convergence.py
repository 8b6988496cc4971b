"""The convergence summary of logs/meta_train.jsonl and its lines in results.md."""

import json

import numpy as np

from experiments.point import SPEC
from mwcnp_jax.convergence import convergence_lines, convergence_summary, last_rows
from mwcnp_jax.results.migrate import upgrade_results
from mwcnp_jax.results.tables import markdown_table

GROUPS = ("layer_0", "layer_1", "log_std")


def _row(iteration, seed, moved=True, epochs=0):
    row = {"iteration": iteration, "seed": seed, "post_update_return": -1.0}
    for i, group in enumerate(GROUPS):
        row[f"offset_cos_meta_update/{group}"] = 0.9 + 0.01 * i + 0.001 * iteration
        if moved:
            row[f"moved_rms/{group}"] = 0.001 * (i + 1) * (iteration + 1) + seed
            row[f"moved_max/{group}"] = 0.01 * (i + 1) * (iteration + 1) + seed
    if moved:
        row["summed_lr"], row["outer_lr"] = 0.006 * (iteration + 1), 0.006
    for k in range(epochs):
        row[f"clip_fraction/epoch_{k}"], row[f"approx_kl/epoch_{k}"] = 0.1 * k, 0.001 * (k + 1)
    return row


def _write_jsonl(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return [json.loads(line) for line in path.read_text().splitlines()]


def _history(tmp_path, **kwargs):
    """Chunk summary rows and per-iteration rows of two seeds (seed 1 logged one iteration less)."""
    rows = [{"chunk": 0, "seconds": 1.0}]
    rows += [_row(it, seed, **kwargs) for it in (0, 10, 19) for seed in (0, 1) if (it, seed) != (19, 1)]
    rows += [{"chunk": 1, "seconds": 1.0}]
    return _write_jsonl(tmp_path / "meta_train.jsonl", rows)


def _record(summary):
    rows = [
        {
            "setting": "1-rollout",
            "method": m,
            "mean": v,
            "std": 0.0,
            "median": v,
            "per_task": [v, v + 1.0, v + 3.0],
            "per_train_seed_mean": [v, v + 2.0],
            "frac_worse_than_pre": None if m == "PRE" else 0.0,
            "n_train_seeds": 2,
            "n_tasks": 3,
            "n_seeds": 2,
        }
        for m, v in (("PRE", 10.0), ("OFFSET", 8.0))
    ]
    record = {"env": "point", "metric": "post_update_loss", "target_task_ids": [0, 1, 2], "rows": rows}
    return upgrade_results(record if summary is None else {**record, "convergence": summary})


def test_summary_keeps_each_seeds_last_row(tmp_path):
    history = _history(tmp_path, epochs=2)
    assert {seed: row["iteration"] for seed, row in last_rows(history).items()} == {0: 19, 1: 10}
    summary = convergence_summary(history)
    assert list(summary) == ["0", "1"]
    seed_0, seed_1 = summary["0"], summary["1"]
    assert seed_0["iteration"] == 19 and seed_1["iteration"] == 10
    assert list(seed_0["moved_rms"]) == list(GROUPS)
    assert np.isclose(seed_0["moved_rms"]["layer_1"], 0.04) and np.isclose(
        seed_1["moved_max"]["log_std"], 1.33
    )
    assert np.isclose(seed_0["summed_lr"], 0.12) and seed_0["outer_lr"] == 0.006
    assert seed_0["clip_fraction"] == {"epoch_0": 0.0, "epoch_1": 0.1}
    assert seed_0["approx_kl"] == {"epoch_0": 0.001, "epoch_1": 0.002}
    assert np.isclose(seed_1["offset_cos"]["log_std"], 0.93)


def test_results_md_shows_the_distance_moved_beside_the_summed_rate(tmp_path):
    summary = convergence_summary(_history(tmp_path, epochs=2))
    table = markdown_table(_record(summary), SPEC)
    line = next(line for line in table.splitlines() if line.startswith("Convergence"))
    assert (
        "seed 0 (iteration 19): layer_0 0.02 / 0.2, layer_1 0.04 / 0.4, log_std 0.06 / 0.6; summed lr 0.12"
        in line
    )
    assert "seed 1 (iteration 10): layer_0 1.01 / 1.11" in line
    assert "epoch_1 clipped 0.10, KL 0.002" in line
    offset = next(line for line in table.splitlines() if line.startswith("Offset"))
    # OFFSET - PRE of the loss: -2 on every task, -2 in both seeds; lower is better
    assert "OFFSET - PRE (1-rollout) -2.00 [-2.00, -2.00] (over training seeds [-2.00, -2.00])" in offset
    assert "better on 100% of tasks" in offset
    assert "seed 0 layer_0 0.92, layer_1 0.93, log_std 0.94; seed 1 layer_0 0.91" in offset


def test_runs_logged_before_the_distances_have_no_convergence_line(tmp_path):
    summary = convergence_summary(_history(tmp_path, moved=False))
    assert summary["0"]["summed_lr"] is None and summary["0"]["moved_rms"] == {}
    lines = convergence_lines(summary, ["OFFSET - PRE +1.00"])
    assert not any(line.startswith("Convergence") for line in lines)
    assert lines[-1].startswith("Offset: OFFSET - PRE +1.00; cos(e, theta - theta_0)")
    # without the cosines either (or without any log), nothing at all
    bare = [
        {k: v for k, v in row.items() if "offset_cos" not in k} for row in _history(tmp_path, moved=False)
    ]
    assert convergence_summary(bare) is None and convergence_summary(None) is None
    assert convergence_lines(None) == []
    assert markdown_table(_record(None), SPEC) == markdown_table(_record(convergence_summary(bare)), SPEC)
    assert "Offset" not in markdown_table(_record(None), SPEC)
