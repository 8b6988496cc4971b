"""The results layer under its former module name: the names of :mod:`mwcnp_jax.results`'s
modules that code imports from here (statistics, record, tables, figures)."""

from mwcnp_jax import methods
from mwcnp_jax.results.figures import (
    FIGURES,
    learning_curve,
    needs_rollouts,
    paired_differences_figure,
    per_task,
    point_trajectories,
    task_parameters,
    violins,
    write_figures,
)
from mwcnp_jax.results.record import (
    merge_seeds,
    on_tasks,
    paired_rows,
    partial_record,
    per_task_by_row,
    physics_summary,
    results_record,
)
from mwcnp_jax.results.stats import lower_is_better, mean_ci95, metric_values, paired_difference, task_values
from mwcnp_jax.results.tables import format_paired, markdown_table, offset_pre_texts, paired_lines

PAIRED_METHODS = methods.pairs("paired")
DATA_PAIRS = methods.pairs("from_data")

__all__ = [
    "DATA_PAIRS",
    "FIGURES",
    "PAIRED_METHODS",
    "format_paired",
    "learning_curve",
    "lower_is_better",
    "markdown_table",
    "mean_ci95",
    "merge_seeds",
    "metric_values",
    "needs_rollouts",
    "offset_pre_texts",
    "on_tasks",
    "paired_difference",
    "paired_differences_figure",
    "paired_lines",
    "paired_rows",
    "partial_record",
    "per_task",
    "per_task_by_row",
    "physics_summary",
    "point_trajectories",
    "results_record",
    "task_parameters",
    "task_values",
    "violins",
    "write_figures",
]
