"""The ``results.json`` record of a run, and the paired differences between its methods.

``results.json`` is an object ``{env, metric, rows, ...}``; each row is
``{setting, method, mean, std, median, n_tasks, n_seeds, per_task, per_task_std, frac_worse_than_pre, n_train_seeds, per_train_seed_mean, mean_ci95, diverged_steps, real_steps}``.
``n_seeds`` counts every (training seed, evaluation seed) pair; ``per_task`` is the metric of
every target task averaged over them, in task order, and ``per_task_std`` its std over them; mean,
std and median are taken over ``per_task``; ``frac_worse_than_pre`` counts cases whose adapted policy scored
worse than the unadapted meta-policy; ``mean_ci95`` is the 95% Student-t interval of the mean over
independent training seeds (``null`` for one seed). ``paired`` holds
``{setting, a, b, mean, ci95, frac_tasks_better, n_tasks, train_seed_ci95}``: the per-task
difference ``a - b`` of two methods (:func:`mwcnp_jax.methods.pairs`), whose cases share the real
rollout and the evaluation noise, with a 95% Student-t interval over the target tasks. A record
written by an earlier version is brought to this shape by :func:`mwcnp_jax.results.migrate.upgrade_results`.
"""

from __future__ import annotations

import jax
import numpy as np

from mwcnp_jax import methods
from mwcnp_jax.convergence import convergence_summary
from mwcnp_jax.results.stats import mean_ci95, merge_cases, paired_difference, seed_difference_ci95, task_values


def merge_seeds(evaluation):
    """:func:`~mwcnp_jax.results.stats.merge_cases` on every leaf of an evaluation tree:
    ``[S, T, E, ...] -> [T, S*E, ...]``."""
    return jax.tree_util.tree_map(merge_cases, evaluation)


def per_task_by_row(record: dict) -> dict[tuple[str, str], list[float]]:
    """``{(setting, method): per_task}`` of a results record."""
    return {(row["setting"], row["method"]): row["per_task"] for row in record["rows"]}


def settings_of(record: dict) -> list[str]:
    """The settings of a results record's rows, in order."""
    return list(dict.fromkeys(row["setting"] for row in record["rows"]))


def paired_rows(record: dict) -> list[dict]:
    """The paired differences of :func:`mwcnp_jax.methods.pairs` (the methods' comparisons, then
    those from data) of every setting of a results record (a pair whose methods the record lacks
    is left out).

    Besides the interval over target tasks (``ci95``), ``train_seed_ci95`` is the 95% interval
    over training seeds of each seed's mean difference (``None`` for one seed or where the rows
    hold no per-seed means).
    """
    per_task = per_task_by_row(record)
    per_seed = {(row["setting"], row["method"]): row["per_train_seed_mean"] for row in record["rows"]}
    return [
        {
            "setting": setting,
            "a": a,
            "b": b,
            **paired_difference(per_task[setting, a], per_task[setting, b], record["metric"]),
            "train_seed_ci95": seed_difference_ci95(per_seed[setting, a], per_seed[setting, b]),
        }
        for setting in settings_of(record)
        for a, b in (*methods.pairs("paired"), *methods.pairs("from_data"))
        if (setting, a) in per_task and (setting, b) in per_task
    ]


def offset_pre_pairs(record: dict) -> list[tuple[str, dict]]:
    """``OFFSET - PRE`` of every setting of a results record that has both rows
    -> ``[(setting, paired difference with its train_seed_ci95)]``."""
    rows = {(row["setting"], row["method"]): row for row in record["rows"]}
    found = []
    for setting in settings_of(record):
        if (setting, "OFFSET") not in rows or (setting, "PRE") not in rows:
            continue
        offset, pre = rows[setting, "OFFSET"], rows[setting, "PRE"]
        paired = paired_difference(offset["per_task"], pre["per_task"], record["metric"])
        paired["train_seed_ci95"] = seed_difference_ci95(offset["per_train_seed_mean"], pre["per_train_seed_mean"])
        found.append((setting, paired))
    return found


def partial_record(stored: dict[str, dict], metric: str) -> dict:
    """The rows of an unfinished evaluation, on the target tasks every setting has stored:
    ``stored`` as from :func:`mwcnp_jax.experiment.store.stored_evaluation` -> a record with the results
    record's ``metric``, ``target_task_ids`` and ``rows`` (``per_task``, ``per_train_seed_mean``),
    which :func:`paired_rows` reads."""
    task_ids = sorted(set.intersection(*(set(part["task_ids"]) for part in stored.values())))
    rows = []
    for setting, part in stored.items():
        kept = [part["task_ids"].index(i) for i in task_ids]
        for method in methods.names():
            if method in part["returns"]:
                values, per_seed = task_values(np.asarray(part["returns"][method])[:, kept], metric)
                rows.append(
                    {
                        "setting": setting,
                        "method": method,
                        "per_task": [float(v) for v in values.mean(axis=1)],
                        "per_train_seed_mean": [float(v) for v in per_seed],
                    }
                )
    return {"metric": metric, "target_task_ids": task_ids, "rows": rows}


def on_tasks(record: dict, task_ids: list[int]) -> dict:
    """``record``'s ``metric``, ``target_task_ids`` and ``rows`` on the target tasks ``task_ids``
    (a subset of its own). Per-seed means cover all of a record's tasks, so they are dropped where
    the subset is smaller, and with them :func:`paired_rows`' intervals over training seeds."""
    if task_ids == record["target_task_ids"]:
        return record
    kept = [record["target_task_ids"].index(i) for i in task_ids]
    rows = [
        {**row, "per_task": [row["per_task"][k] for k in kept], "per_train_seed_mean": None}
        for row in record["rows"]
    ]
    return {"metric": record["metric"], "target_task_ids": list(task_ids), "rows": rows}


def physics_summary(evaluations: dict, meta_history: list | None) -> dict:
    """Diverged physics steps per stage: ``{"meta_train", "evaluation"}``
    -> ``{"diverged", "steps", "fraction"}`` (``meta_train`` from the chunk rows of ``logs/meta_train.jsonl``; None
    where those rows carry no count)."""

    def entry(diverged: int, steps: int) -> dict:
        return {"diverged": diverged, "steps": steps, "fraction": diverged / steps if steps else 0.0}

    counts = np.zeros(2, np.int64)
    for evaluation in evaluations.values():
        for value in evaluation.physics.values():
            counts += np.asarray(value, np.int64).reshape(-1, 2).sum(0)
    chunks = [row for row in meta_history or [] if "chunk" in row]
    counted = bool(chunks) and all("diverged_steps" in row for row in chunks)
    return {
        "meta_train": entry(
            sum(int(row["diverged_steps"]) for row in chunks), sum(int(row["real_steps"]) for row in chunks)
        )
        if counted
        else None,
        "evaluation": entry(int(counts[0]), int(counts[1])),
    }


def result_row(setting: str, method: str, by_seed, metric: str) -> dict:
    """The ``results.json`` row of one method in one setting; ``by_seed``: the setting's
    ``TaskEvaluation`` with leaves ``[train_seeds, tasks, eval_seeds]``."""
    returns = merge_cases(by_seed.returns[method])  # [tasks, cases]
    reference = merge_cases(by_seed.returns[methods.REFERENCE])
    values, per_train_seed = task_values(by_seed.returns[method], metric)
    per_task = values.mean(axis=1)
    diverged, steps = np.asarray(by_seed.physics[method], np.int64).reshape(-1, 2).sum(0)
    return {
        "setting": setting,
        "method": method,
        "mean": float(per_task.mean()),
        "std": float(per_task.std()),
        "median": float(np.median(per_task)),
        "n_tasks": int(values.shape[0]),
        "n_seeds": int(values.shape[1]),
        "per_task": [float(v) for v in per_task],
        "per_task_std": [float(v) for v in values.std(axis=1)],
        "frac_worse_than_pre": None if method == methods.REFERENCE else float(np.mean(returns < reference)),
        "n_train_seeds": int(len(per_train_seed)),
        "per_train_seed_mean": [float(v) for v in per_train_seed],
        "mean_ci95": mean_ci95(per_train_seed),
        "diverged_steps": int(diverged),  # in the evaluation rollouts of this row
        "real_steps": int(steps),
    }


def results_record(env, spec, evaluations: dict, cnp_history: list, meta_history: list | None = None) -> dict:
    """``evaluations``: ``{setting: TaskEvaluation}`` with leaves ``[train_seeds, tasks, eval_seeds]``;
    ``meta_history``: the rows of ``logs/meta_train.jsonl`` (for the diverged-step count)."""
    rows = [
        result_row(setting.name, method, evaluations[setting.name], spec.metric)
        for setting in spec.settings
        for method in methods.names()
    ]
    lengths = {
        setting.name: {
            kind: [float(v) for v in merge_seeds(evaluations[setting.name]).episode_length[kind].mean(1)]
            for kind in ("real", "imagined")
        }
        for setting in spec.settings
    }
    record = {
        "env": env.name,
        "metric": spec.metric,
        "episode_length_per_task": lengths,
        "target_task_ids": [int(i) for i in env.target_task_ids],
        "rows": rows,
        "paper": spec.paper,
        "cnp_validation_nll": [h["validation_nll"] for h in cnp_history],
        "physics": physics_summary(evaluations, meta_history),
    }
    record["paired"] = paired_rows(record)
    record["convergence"] = convergence_summary(meta_history)
    return record
