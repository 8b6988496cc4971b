"""Results in the paper's format: the ``results.json`` record, the Markdown table and figures.

``results.json`` is an object ``{env, metric, rows, ...}``; each row is
``{setting, method, mean, std, median, n_tasks, n_seeds, per_task, per_task_std, frac_worse_than_pre,
n_train_seeds, per_train_seed_mean, mean_ci95}``. ``n_seeds`` counts every (training seed,
evaluation seed) pair; ``per_task`` is the metric of every target task averaged over them, in task
order, and ``per_task_std`` its std over them; mean, std and median are taken over ``per_task``; ``frac_worse_than_pre`` counts cases whose
adapted policy scored worse than the unadapted meta-policy; ``mean_ci95`` is the 95% Student-t
interval of the mean over independent training seeds (``null`` for one seed). ``paired`` holds
``{setting, a, b, mean, ci95, frac_tasks_better, n_tasks}``: the per-task difference ``a - b``
of two methods (MWCNP against NORML-1 and ORACLE), whose cases share the real rollout and the
evaluation noise, with a 95% Student-t interval over the target tasks.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np
from scipy import stats as scipy_stats

from mwcnp_jax.convergence import convergence_lines, convergence_summary
from mwcnp_jax.io import atomic_write_bytes

TABLE_METHODS = ("MWCNP", "NORML-1", "ORACLE", "PRE", "OFFSET", "DATA")
ADAPTED_METHODS = ("NORML-1", "MWCNP", "ORACLE")  # the three the paper's figures compare


def lower_is_better(metric: str) -> bool:
    return metric == "post_update_loss"


def metric_values(returns: np.ndarray, metric: str) -> np.ndarray:
    """Turn mean returns into the reported metric (the loss is minus the return)."""
    return -returns if lower_is_better(metric) else returns


def per_task_by_row(record: dict) -> dict[tuple[str, str], list[float]]:
    """``{(setting, method): per_task}`` of a results record."""
    return {(row["setting"], row["method"]): row["per_task"] for row in record["rows"]}


def merge_seeds(evaluation):
    """Fold the training-seed axis into the evaluation-seed axis: ``[S, T, E, ...] -> [T, S*E, ...]``.

    Case ``(task, 0)`` is then the first training seed's first evaluation seed.
    """

    def merge(x):
        x = np.asarray(x)
        return np.swapaxes(x, 0, 1).reshape(x.shape[1], x.shape[0] * x.shape[2], *x.shape[3:])

    return jax.tree_util.tree_map(merge, evaluation)


def task_values(returns_by_seed, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """One method's returns ``[train_seeds, tasks, eval_seeds]`` as the reported metric
    -> ``(cases [tasks, train_seeds * eval_seeds], per training seed's mean [train_seeds])``; a
    task's value in the tables is the mean of its cases."""
    values = metric_values(np.asarray(returns_by_seed), metric)
    return merge_seeds(values), values.mean((1, 2))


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


def format_paired(name: str, paired: dict) -> str:
    ci, seed_ci = paired["ci95"], paired.get("train_seed_ci95")
    ci_text = "" if ci is None else f" [{ci[0]:+.2f}, {ci[1]:+.2f}]"
    seed_text = "" if seed_ci is None else f" (over training seeds [{seed_ci[0]:+.2f}, {seed_ci[1]:+.2f}])"
    return (
        f"{name} {paired['mean']:+.2f}{ci_text}{seed_text}, "
        f"better on {100 * paired['frac_tasks_better']:.0f}% of tasks"
    )


PAIRED_METHODS = (("MWCNP", "NORML-1"), ("MWCNP", "ORACLE"))
DATA_PAIRS = (("DATA", "PRE"), ("ORACLE", "OFFSET"))
"""How much of the adaptation comes from data: the data step alone against no step, and the
whole step on all the real rollouts against the offset alone (the data-free part of the step)."""


def paired_rows(record: dict) -> list[dict]:
    """The paired differences ``PAIRED_METHODS`` and ``DATA_PAIRS`` of every setting of a
    results record (a pair whose methods the record lacks is left out).

    Besides the interval over target tasks (``ci95``), ``train_seed_ci95`` is the 95% interval
    over training seeds of each seed's mean difference (``None`` for one seed).
    """
    per_task = per_task_by_row(record)
    per_seed = {(row["setting"], row["method"]): row.get("per_train_seed_mean") for row in record["rows"]}
    settings = dict.fromkeys(row["setting"] for row in record["rows"])

    def over_seeds(setting, a, b):
        if per_seed[setting, a] is None or per_seed[setting, b] is None:
            return None
        return mean_ci95(np.subtract(per_seed[setting, a], per_seed[setting, b]))

    return [
        {
            "setting": setting,
            "a": a,
            "b": b,
            **paired_difference(per_task[setting, a], per_task[setting, b], record["metric"]),
            "train_seed_ci95": over_seeds(setting, a, b),
        }
        for setting in settings
        for a, b in (*PAIRED_METHODS, *DATA_PAIRS)
        if (setting, a) in per_task and (setting, b) in per_task
    ]


def partial_record(stored: dict[str, dict], metric: str) -> dict:
    """The rows of an unfinished evaluation, on the target tasks every setting has stored:
    ``stored`` as from :func:`mwcnp_jax.pipeline.stored_evaluation` -> a record with the results
    record's ``metric``, ``target_task_ids`` and ``rows`` (``per_task``, ``per_train_seed_mean``),
    which :func:`paired_rows` reads."""
    task_ids = sorted(set.intersection(*(set(part["task_ids"]) for part in stored.values())))
    rows = []
    for setting, part in stored.items():
        kept = [part["task_ids"].index(i) for i in task_ids]
        for method in TABLE_METHODS:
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
    """Diverged physics steps per stage: ``{"meta_train", "evaluation"}`` -> ``{"diverged",
    "steps", "fraction"}`` (``meta_train`` from the chunk rows of ``logs/meta_train.jsonl``; None
    where those rows predate the count)."""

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


def results_record(env, spec, evaluations: dict, cnp_history: list, meta_history: list | None = None) -> dict:
    """``evaluations``: ``{setting: TaskEvaluation}`` with leaves ``[train_seeds, tasks, eval_seeds]``;
    ``meta_history``: the rows of ``logs/meta_train.jsonl`` (for the diverged-step count)."""
    rows = []
    for setting in spec.settings:
        by_seed = evaluations[setting.name]
        evaluation = merge_seeds(by_seed)
        pre = np.asarray(evaluation.returns["PRE"])  # [tasks, cases]
        for method in TABLE_METHODS:
            returns = np.asarray(evaluation.returns[method])
            values, per_train_seed = task_values(by_seed.returns[method], spec.metric)
            per_task = values.mean(axis=1)
            diverged, steps = np.asarray(by_seed.physics[method], np.int64).reshape(-1, 2).sum(0)
            rows.append(
                {
                    "setting": setting.name,
                    "method": method,
                    "mean": float(per_task.mean()),
                    "std": float(per_task.std()),
                    "median": float(np.median(per_task)),
                    "n_tasks": int(values.shape[0]),
                    "n_seeds": int(values.shape[1]),
                    "per_task": [float(v) for v in per_task],
                    "per_task_std": [float(v) for v in values.std(axis=1)],
                    "frac_worse_than_pre": None if method == "PRE" else float(np.mean(returns < pre)),
                    "n_train_seeds": int(len(per_train_seed)),
                    "per_train_seed_mean": [float(v) for v in per_train_seed],
                    "mean_ci95": mean_ci95(per_train_seed),
                    "diverged_steps": int(diverged),  # in the evaluation rollouts of this row
                    "real_steps": int(steps),
                }
            )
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


def offset_pre_texts(record: dict) -> list[str]:
    """``OFFSET - PRE`` of every setting of a results record that has both rows, formatted as
    :func:`format_paired` (with the interval over training seeds where there are several)."""
    rows = {(row["setting"], row["method"]): row for row in record["rows"]}
    texts = []
    for setting in dict.fromkeys(row["setting"] for row in record["rows"]):
        if (setting, "OFFSET") not in rows or (setting, "PRE") not in rows:
            continue
        offset, pre = rows[setting, "OFFSET"], rows[setting, "PRE"]
        paired = paired_difference(offset["per_task"], pre["per_task"], record["metric"])
        if offset.get("per_train_seed_mean") and pre.get("per_train_seed_mean"):
            paired["train_seed_ci95"] = mean_ci95(
                np.subtract(offset["per_train_seed_mean"], pre["per_train_seed_mean"])
            )
        texts.append(format_paired(f"OFFSET - PRE ({setting})", paired))
    return texts


def paired_lines(paired: list[dict]) -> list[str]:
    """``results.json``'s ``paired`` entries as text: per setting, the methods' comparisons and,
    on a line of their own, how much of the adaptation comes from data (``DATA_PAIRS``); each
    line is preceded by a blank one."""
    lines = []
    for setting in dict.fromkeys(p["setting"] for p in paired):
        for pairs, head in (
            (PAIRED_METHODS, "Paired over the target tasks"),
            (
                DATA_PAIRS,
                "From data (DATA - PRE: the data step alone; ORACLE - OFFSET: the real rollouts over the offset alone)",
            ),
        ):
            texts = [
                format_paired(f"{p['a']} - {p['b']}", p)
                for p in paired
                if p["setting"] == setting and (p["a"], p["b"]) in pairs
            ]
            if texts:
                lines += [
                    "",
                    f"{head} ({setting}; same real rollout and evaluation noise, "
                    "95% Student-t interval over tasks): " + "; ".join(texts),
                ]
    return lines


def markdown_table(record: dict, spec) -> str:
    metric = record["metric"].replace("_", " ")
    lines = [
        f"# {record['env']}: {metric} on {len(record['target_task_ids'])} unseen target tasks",
        "",
        f"| setting | method | {metric}: mean +- std (median) | 95% CI of the mean over training seeds "
        "| paper | worse than PRE | tasks x seeds |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in record["rows"]:
        paper = spec.paper.get(row["setting"], {}).get(row["method"])
        paper_text = "-"
        if paper:
            median = "-" if paper.get("median") is None else f"{paper['median']:.2f}"
            paper_text = f"{paper['mean']:.2f} +- {paper['std']:.2f} ({median})"
        worse = "-" if row["frac_worse_than_pre"] is None else f"{100 * row['frac_worse_than_pre']:.0f}%"
        ci = row.get("mean_ci95")
        ci_text = "-" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}] ({row['n_train_seeds']} seeds)"
        lines.append(
            f"| {row['setting']} | {row['method']} | {row['mean']:.2f} +- {row['std']:.2f} "
            f"({row['median']:.2f}) | {ci_text} | {paper_text} | {worse} | {row['n_tasks']} x {row['n_seeds']} |"
        )
    for setting, lengths in record.get("episode_length_per_task", {}).items():
        real, imagined = np.asarray(lengths["real"]), np.asarray(lengths["imagined"])
        lines += [
            "",
            f"Episode length under the meta-policy ({setting}): real {real.mean():.1f}, "
            f"hallucinated {imagined.mean():.1f} (mean over target tasks; hallucinated / real "
            f"{imagined.mean() / max(real.mean(), 1e-9):.2f}; "
            f"per-task mean absolute gap {np.abs(real - imagined).mean():.1f})",
        ]
    lines += paired_lines(record.get("paired", []))
    lines += convergence_lines(record.get("convergence"), offset_pre_texts(record))
    diverged_rows = [r for r in record["rows"] if r.get("diverged_steps")]
    if diverged_rows:
        lines += [
            "",
            "**Physics diverged** in the evaluation rollouts of "
            + ", ".join(
                f"{r['setting']} {r['method']} ({r['diverged_steps']} of {r['real_steps']} steps)"
                for r in diverged_rows
            )
            + ": those rows score steps the divergence guard stopped.",
        ]
    meta_train = (record.get("physics") or {}).get("meta_train")
    if meta_train and meta_train["diverged"]:
        lines += [
            "",
            f"**Physics diverged** in {meta_train['diverged']} of {meta_train['steps']} meta-training steps.",
        ]
    if "stage_seconds" in record:
        lines += [
            "",
            "Wall time per stage (s): "
            + ", ".join(f"{k} {v:.1f}" for k, v in record["stage_seconds"].items()),
        ]
    return "\n".join(lines) + "\n"


def _pyplot():
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    import io

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(path, buffer.getvalue())


def _rows(record, setting):
    return {r["method"]: r for r in record["rows"] if r["setting"] == setting}


def _settings(record) -> list[str]:
    return list(dict.fromkeys(row["setting"] for row in record["rows"]))


def metric_label(metric: str) -> str:
    """Axis label of a metric, with its unit and direction."""
    if lower_is_better(metric):
        return "post-update loss\n(minus the return; lower is better)"
    return "post-update return\n(sum of rewards; higher is better)"


def task_parameters(env, record) -> tuple[np.ndarray, str]:
    """Each target task's parameter ``[tasks]`` (``env.describe_tasks``) and its axis label."""
    import jax.numpy as jnp

    ids = jnp.asarray(record["target_task_ids"])
    values = np.asarray(env.describe_tasks(env.task_params(ids)), np.float64)
    return values, env.task_parameter_label


# Methods in the order they are drawn, each with one colour and marker in every figure.
METHOD_STYLE = {
    "PRE": ("0.55", "s"),
    "OFFSET": ("tab:purple", "v"),
    "DATA": ("tab:brown", "^"),
    "NORML-1": ("tab:red", "o"),
    "MWCNP": ("tab:green", "D"),
    "ORACLE": ("tab:blue", "x"),
}
FIGURE_WIDTH = 7.0  # inches: one page width at 120 dpi (840 px)


def per_task(env, spec, evaluations, record, folder: Path) -> None:
    """The metric of every method against each target task's parameter, one figure per setting
    (error bars: std over the task's cases, where the record carries it)."""
    plt = _pyplot()
    params, label = task_parameters(env, record)
    order = np.argsort(params)
    many = len(params) > 20  # markers only: lines and error bars would hide each other
    for setting in _settings(record):
        rows = _rows(record, setting)
        fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 3.6))
        for method, (color, marker) in METHOD_STYLE.items():
            if method not in rows:
                continue
            values = np.asarray(rows[method]["per_task"])[order]
            std = rows[method].get("per_task_std")
            ax.errorbar(
                params[order],
                values,
                yerr=None if std is None or many else np.asarray(std)[order],
                color=color,
                marker=marker,
                ms=3 if many else 5,
                lw=0 if many else 1.2,
                alpha=0.8,
                capsize=2,
                label=method,
            )
        ax.set_xlabel(label)
        ax.set_ylabel(metric_label(record["metric"]))
        ax.set_title(f"{record['env']}, {setting}: {len(params)} target tasks")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, ncol=3, loc="best")
        _save(fig, folder / f"per_task_{setting}.png")
        plt.close(fig)


def paired_differences(env, spec, evaluations, record, folder: Path) -> None:
    """MWCNP - NORML-1 and MWCNP - ORACLE per target task against its parameter, one panel per
    setting, with the mean difference and its 95% interval over the tasks as a band."""
    plt = _pyplot()
    params, label = task_parameters(env, record)
    per_task_values = per_task_by_row(record)
    settings = [
        s
        for s in _settings(record)
        if all((s, m) in per_task_values for pair in PAIRED_METHODS for m in pair)
    ]
    better = "below 0: MWCNP better" if lower_is_better(record["metric"]) else "above 0: MWCNP better"
    fig, axes = plt.subplots(
        len(settings), 1, figsize=(FIGURE_WIDTH, 3.0 * len(settings)), squeeze=False, sharex=True
    )
    for ax, setting in zip(axes[:, 0], settings, strict=True):
        for (a, b), offset in zip(PAIRED_METHODS, (-0.15, 0.15), strict=True):
            color, marker = METHOD_STYLE[b]
            difference = np.asarray(per_task_values[setting, a]) - np.asarray(per_task_values[setting, b])
            paired = paired_difference(
                per_task_values[setting, a], per_task_values[setting, b], record["metric"]
            )
            ci = paired["ci95"] or [paired["mean"]] * 2
            spread = offset * (np.ptp(params) / max(len(params), 1))  # side by side at one task
            ax.plot(
                params + spread,
                difference,
                marker,
                color=color,
                ms=4,
                alpha=0.8,
                label=f"{a} - {b}: {paired['mean']:+.2f} [{ci[0]:+.2f}, {ci[1]:+.2f}]",
            )
            ax.axhspan(ci[0], ci[1], color=color, alpha=0.15)
            ax.axhline(paired["mean"], color=color, lw=1)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_ylabel(f"difference per task\n({better})")
        ax.set_title(
            f"{record['env']}, {setting}: paired over {len(params)} target tasks "
            "(band: 95% interval of the mean)",
            fontsize=9,
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    axes[-1, 0].set_xlabel(label)
    _save(fig, folder / "paired_differences.png")
    plt.close(fig)


def point_trajectories(env, spec, evaluations, record, folder: Path, n_tasks: int = 4) -> None:
    """Real, imagined and adapted point trajectories for a few target tasks (positions = 2 obs)."""
    plt = _pyplot()
    setting = spec.settings[0]
    evaluation = evaluations[setting.name]
    picks = np.linspace(0, len(env.target_task_ids) - 1, n_tasks).astype(int)
    params, _ = task_parameters(env, record)
    fig, axes = plt.subplots(
        1, n_tasks, figsize=(2.0 * FIGURE_WIDTH, 2.0 * FIGURE_WIDTH / n_tasks), squeeze=False
    )

    def path(t, index):
        obs = np.asarray(t.obs)[index]
        last = np.asarray(t.next_obs)[index][-1:]
        return 2.0 * np.concatenate([obs, last])

    for ax, task in zip(axes[0], picks, strict=True):
        seed = 0
        ax.plot(*path(evaluation.real, (task, seed)).T, "k-o", label="real rollout", ms=3)
        imagined = evaluation.imagined
        for j in range(np.asarray(imagined.obs).shape[2]):
            ax.plot(
                *path(imagined, (task, seed, j)).T,
                "--",
                color="tab:orange",
                alpha=0.7,
                label="hallucinated" if j == 0 else None,
            )
        for method in ("MWCNP", "ORACLE", "NORML-1"):
            ax.plot(
                *path(evaluation.evaluated[method], (task, seed)).T,
                "-",
                color=METHOD_STYLE[method][0],
                label=f"adapted ({method})",
            )
        ax.plot(1.0, 0.0, "r*", ms=14, label="goal")
        ax.set_xlim(-2.05, 2.05)
        ax.set_ylim(-2.05, 2.05)
        ax.set_aspect("equal")
        ax.set_xlabel("x position")
        ax.set_title(f"target task {env.target_task_ids[task]}, phi = {params[task]:+.2f} rad", fontsize=9)
    axes[0][0].set_ylabel("y position")
    axes[0][0].legend(fontsize=7, loc="lower left")
    _save(fig, folder / "point_trajectories.png")
    plt.close(fig)


def violins(env, spec, evaluations, record, folder: Path) -> None:
    """Violin plots of the per-task metric for each method, one figure per setting (Walker)."""
    plt = _pyplot()
    for setting in _settings(record):
        rows = _rows(record, setting)
        methods = [m for m in METHOD_STYLE if m in rows]
        fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 3.6))
        parts = ax.violinplot([rows[m]["per_task"] for m in methods], showmedians=True)
        for body, method in zip(parts["bodies"], methods, strict=True):
            body.set_facecolor(METHOD_STYLE[method][0])
        ax.set_xticks(np.arange(1, len(methods) + 1), methods)
        ax.set_ylabel(metric_label(record["metric"]))
        ax.set_title(
            f"{record['env']}, {setting}: per-task mean over {rows[methods[0]]['n_tasks']} target "
            "tasks (line: median)",
            fontsize=9,
        )
        ax.grid(alpha=0.3, axis="y")
        _save(fig, folder / f"violins_{setting}.png")
        plt.close(fig)


def learning_curve(history: list[dict], env_name: str, folder: Path) -> None:
    """Pre- and post-update return against the meta-iteration, one thin line per training seed
    and their mean (from the ``{iteration, seed, ...}`` rows of the meta-training history; a
    history without them, from before they were logged, is drawn per chunk) -> ``learning_curve.png``."""
    plt = _pyplot()
    rows = [r for r in history if "iteration" in r and "seed" in r]
    x_label = "meta-iteration"
    if not rows:
        rows = [{**r, "iteration": r["chunk"], "seed": 0} for r in history if "chunk" in r]
        x_label = "chunk (mean over its iterations and the seeds)"
    fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 3.6))
    seeds = sorted({r["seed"] for r in rows})
    for name, color in (("pre_update_return", METHOD_STYLE["PRE"][0]), ("post_update_return", "tab:orange")):
        curves = {s: [(r["iteration"], r[name]) for r in rows if r["seed"] == s] for s in seeds}
        for curve in curves.values():
            if len(seeds) > 1:
                ax.plot(*zip(*curve, strict=True), color=color, alpha=0.3, lw=0.8)
        iterations = sorted({r["iteration"] for r in rows})
        mean = [np.mean([r[name] for r in rows if r["iteration"] == i]) for i in iterations]
        ax.plot(iterations, mean, color=color, lw=1.8, label=name.replace("_", " "))
    ax.set_xlabel(x_label)
    ax.set_ylabel("return (mean over the iteration's rollouts)")
    ax.set_title(f"{env_name}: meta-training, {len(seeds)} seed(s)")
    ax.legend()
    folder.mkdir(parents=True, exist_ok=True)
    _save(fig, folder / "learning_curve.png")
    plt.close(fig)


FIGURES = {
    "per_task": per_task,
    "paired_differences": paired_differences,
    "point_trajectories": point_trajectories,
    "violins": violins,
}
NEEDS_ROLLOUTS = frozenset({"point_trajectories"})  # the others are drawn from the record alone


def needs_rollouts(figures) -> bool:
    """Whether any of the named ``figures`` draws the evaluation's rollouts."""
    return bool(NEEDS_ROLLOUTS & set(figures))


def write_figures(env, spec, evaluations, record, folder: Path) -> list[str]:
    """All of ``spec.figures``; ``evaluations`` as for :func:`results_record`, or ``None`` to draw
    only the figures a stored ``results.json`` record holds the data of. -> the names drawn."""
    folder.mkdir(parents=True, exist_ok=True)
    merged = None if evaluations is None else {name: merge_seeds(e) for name, e in evaluations.items()}
    drawn = [name for name in spec.figures if merged is not None or name not in NEEDS_ROLLOUTS]
    for name in drawn:
        FIGURES[name](env, spec, merged, record, folder)
    return drawn
