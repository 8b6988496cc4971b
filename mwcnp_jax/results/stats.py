"""The statistics of the results: the reported metric, per-task values, intervals and paired
differences (numpy and scipy only)."""

from __future__ import annotations

import numpy as np
from scipy import stats as scipy_stats


def lower_is_better(metric: str) -> bool:
    """Whether a lower value of ``metric`` is better (the loss)."""
    return metric == "post_update_loss"


def metric_values(returns: np.ndarray, metric: str) -> np.ndarray:
    """Turn mean returns into the reported metric (the loss is minus the return)."""
    return -returns if lower_is_better(metric) else returns


def merge_cases(x) -> np.ndarray:
    """Fold the training-seed axis into the evaluation-seed axis: ``[S, T, E, ...] -> [T, S*E, ...]``.

    Case ``(task, 0)`` is then the first training seed's first evaluation seed.
    """
    x = np.asarray(x)
    return np.swapaxes(x, 0, 1).reshape(x.shape[1], x.shape[0] * x.shape[2], *x.shape[3:])


def task_values(returns_by_seed, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """One method's returns ``[train_seeds, tasks, eval_seeds]`` as the reported metric
    -> ``(cases [tasks, train_seeds * eval_seeds], per training seed's mean [train_seeds])``; a
    task's value in the tables is the mean of its cases."""
    values = metric_values(np.asarray(returns_by_seed), metric)
    return merge_cases(values), values.mean((1, 2))


def mean_ci95(values: np.ndarray) -> list[float] | None:
    """95% Student-t interval of the mean of independent values ``[n]`` (None for one value)."""
    values = np.asarray(values, np.float64)
    if len(values) < 2:
        return None
    half = scipy_stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / np.sqrt(len(values))
    return [float(values.mean() - half), float(values.mean() + half)]


def paired_difference(a, b, metric: str) -> dict:
    """``a - b`` of two methods' (or runs') ``per_task [tasks]`` values on the same target tasks
    -> ``{mean, ci95, frac_tasks_better, n_tasks}``; "better" is lower for a loss metric."""
    difference = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    better = difference < 0 if lower_is_better(metric) else difference > 0
    return {
        "mean": float(difference.mean()),
        "ci95": mean_ci95(difference),
        "frac_tasks_better": float(np.mean(better)),
        "n_tasks": int(len(difference)),
    }


def seed_difference_ci95(a: list[float] | None, b: list[float] | None) -> list[float] | None:
    """The 95% interval over training seeds of ``a - b``, two methods' per training seed means
    ``[train_seeds]`` (None where either is None or there is one seed)."""
    if a is None or b is None:
        return None
    return mean_ci95(np.subtract(a, b))
