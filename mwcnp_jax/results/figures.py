"""The figures of a run's ``figures/`` folder; matplotlib is imported when one is drawn.

Every figure function takes ``(env, spec, evaluations, record, folder)``: ``evaluations`` as for
:func:`mwcnp_jax.results.record.results_record` with the seed axes merged (or ``None`` where only
the stored record is at hand), ``record`` a results record in the current shape.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mwcnp_jax import methods
from mwcnp_jax.io import atomic_write_bytes
from mwcnp_jax.results.record import merge_seeds, per_task_by_row, settings_of
from mwcnp_jax.results.stats import lower_is_better, paired_difference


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


FIGURE_WIDTH = 7.0  # inches: one page width at 120 dpi (840 px)


def per_task(env, spec, evaluations, record, folder: Path) -> None:
    """The metric of every method against each target task's parameter, one figure per setting
    (error bars: std over the task's cases, where the record carries it)."""
    plt = _pyplot()
    params, label = task_parameters(env, record)
    order = np.argsort(params)
    many = len(params) > 20  # markers only: lines and error bars would hide each other
    for setting in settings_of(record):
        rows = _rows(record, setting)
        fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 3.6))
        for method in methods.drawn(rows):
            color, marker, _ = methods.by_name(method).style
            values = np.asarray(rows[method]["per_task"])[order]
            std = rows[method]["per_task_std"]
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


def paired_differences_figure(env, spec, evaluations, record, folder: Path) -> None:
    """The methods' paired differences (``mwcnp_jax.methods.pairs("paired")``: MWCNP - NORML-1
    and MWCNP - ORACLE) per target task against its parameter, one panel per setting, with the
    mean difference and its 95% interval over the tasks as a band -> ``paired_differences.png``."""
    plt = _pyplot()
    params, label = task_parameters(env, record)
    per_task_values = per_task_by_row(record)
    pairs = methods.pairs("paired")
    settings = [
        s for s in settings_of(record) if all((s, m) in per_task_values for pair in pairs for m in pair)
    ]
    first = " / ".join(dict.fromkeys(a for a, _ in pairs))
    better = f"{'below' if lower_is_better(record['metric']) else 'above'} 0: {first} better"
    offsets = np.linspace(-0.15, 0.15, len(pairs)) if len(pairs) > 1 else np.zeros(1)
    fig, axes = plt.subplots(
        len(settings), 1, figsize=(FIGURE_WIDTH, 3.0 * len(settings)), squeeze=False, sharex=True
    )
    for ax, setting in zip(axes[:, 0], settings, strict=True):
        for (a, b), offset in zip(pairs, offsets, strict=True):
            color, marker, _ = methods.by_name(b).style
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
        for method in methods.drawn([m.name for m in methods.METHODS if m.adapts]):
            ax.plot(
                *path(evaluation.evaluated[method], (task, seed)).T,
                "-",
                color=methods.by_name(method).style.color,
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
    for setting in settings_of(record):
        rows = _rows(record, setting)
        names = methods.drawn(rows)
        fig, ax = plt.subplots(figsize=(FIGURE_WIDTH, 3.6))
        parts = ax.violinplot([rows[m]["per_task"] for m in names], showmedians=True)
        for body, method in zip(parts["bodies"], names, strict=True):
            body.set_facecolor(methods.by_name(method).style.color)
        ax.set_xticks(np.arange(1, len(names) + 1), names)
        ax.set_ylabel(metric_label(record["metric"]))
        ax.set_title(
            f"{record['env']}, {setting}: per-task mean over {rows[names[0]]['n_tasks']} target "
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
    for name, color in (("pre_update_return", methods.by_name(methods.REFERENCE).style.color), ("post_update_return", "tab:orange")):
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
    "paired_differences": paired_differences_figure,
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
