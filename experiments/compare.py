"""Paired comparison of two runs on the target tasks both have:
``python -m experiments.compare RUN_A RUN_B``.

For every setting and method of both runs, prints ``B - A`` of the per-task metric with its 95%
Student-t interval over the target tasks and the share of tasks where B is better (lower for a
loss), then each run's own paired differences (MWCNP - NORML-1, DATA - PRE, ...) on those tasks.
Meant for runs that evaluate the same trained models under two evaluation configs
(``--reuse-training-from``), where every other method's rows match exactly. A run whose
evaluation is unfinished enters with the batches of target tasks it has stored so far.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

from experiments.cli import EXPERIMENTS, entry_point, fail
from mwcnp_jax.io import FileFormatError, read_json
from mwcnp_jax.pipeline import stored_evaluation
from mwcnp_jax.results.migrate import upgrade_results
from mwcnp_jax.results.record import on_tasks, paired_rows, partial_record, per_task_by_row
from mwcnp_jax.results.stats import paired_difference
from mwcnp_jax.results.tables import format_paired
from mwcnp_jax.schemas import RESULTS, read_checked


def _finished_record(path: Path) -> dict:
    """``path`` (a ``results.json``), checked against the results schema and its own task count,
    in the current shape (:func:`~mwcnp_jax.results.migrate.upgrade_results`)."""
    record = read_checked(path, "results", RESULTS)
    n_tasks = len(record["target_task_ids"])
    for i, row in enumerate(record["rows"]):
        if len(row["per_task"]) != n_tasks:
            raise FileFormatError(
                f"results {path}: $.rows[{i}].per_task has {len(row['per_task'])} "
                f"values for {n_tasks} target tasks"
            )
    return upgrade_results(record)


def _record(run: Path) -> tuple[dict, str]:
    """A run's results record -> ``(record, how it was read)``: ``results.json`` where the run
    finished, else a partial record from its stored evaluation batches."""
    if (run / "results.json").exists() or not (run / "evaluation").is_dir():
        return _finished_record(run / "results.json"), "finished"
    metric = _metric_of(run / "config.json")
    record = partial_record(stored_evaluation(run), metric)
    return record, f"unfinished: {len(record['target_task_ids'])} target tasks evaluated so far"


def _metric_of(config_path: Path) -> str:
    """The metric of the experiment whose environment a run's ``config.json`` names."""
    env = read_json(config_path, "run config").get("env")
    name = env.get("name") if isinstance(env, dict) else None
    if name not in EXPERIMENTS:
        raise FileFormatError(
            f"run config {config_path}: $.env.name is {name!r}, not one of {', '.join(EXPERIMENTS)}"
        )
    return importlib.import_module(f"experiments.{name}").SPEC.metric


def compare(run_a: Path, run_b: Path) -> list[str]:
    """``B - A`` per (setting, method) of both runs, then each run's paired differences, on the
    target tasks both runs have."""
    (a, how_a), (b, how_b) = _record(run_a), _record(run_b)
    if a["metric"] != b["metric"]:
        raise ValueError(f"{run_a} reports {a['metric']} and {run_b} {b['metric']}; nothing to pair")
    common = [i for i in a["target_task_ids"] if i in set(b["target_task_ids"])]
    if not common:
        raise ValueError(f"{run_a} and {run_b} have no target task in common; nothing to pair")
    a, b = on_tasks(a, common), on_tasks(b, common)
    lines = [f"A = {run_a} ({how_a}), B = {run_b} ({how_b}); {len(common)} target tasks in common"]
    rows_a, rows_b = per_task_by_row(a), per_task_by_row(b)
    for (setting, method), values_a in rows_a.items():
        if (setting, method) in rows_b:
            paired = paired_difference(rows_b[setting, method], values_a, a["metric"])
            lines.append(format_paired(f"{setting} {method}: B - A", paired))
    for name, record in (("A", a), ("B", b)):
        lines += [
            format_paired(f"{p['setting']} {name}: {p['a']} - {p['b']}", p) for p in paired_rows(record)
        ]
    return lines


@entry_point
def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.compare", description=__doc__.split("\n\n")[1]
    )
    parser.add_argument("run_a", type=Path)
    parser.add_argument("run_b", type=Path)
    args = parser.parse_args(argv)
    try:
        lines = compare(args.run_a, args.run_b)
    except (FileFormatError, ValueError) as err:
        fail(str(err))
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1:])
