"""The Markdown of a run's ``results.md``: the table beside the paper and the lines below it."""

from __future__ import annotations

import numpy as np

from mwcnp_jax import methods
from mwcnp_jax.convergence import convergence_lines
from mwcnp_jax.results.record import offset_pre_pairs

DATA_HEAD = (
    "From data (DATA - PRE: the data step alone; ORACLE - OFFSET: the real rollouts over the offset alone)"
)


def format_paired(name: str, paired: dict) -> str:
    """One paired difference (``mean``, ``ci95``, ``frac_tasks_better`` and optionally
    ``train_seed_ci95``) as ``"NAME +m [lo, hi] (over training seeds [lo, hi]), better on p% of tasks"``."""
    ci, seed_ci = paired["ci95"], paired.get("train_seed_ci95")
    ci_text = "" if ci is None else f" [{ci[0]:+.2f}, {ci[1]:+.2f}]"
    seed_text = "" if seed_ci is None else f" (over training seeds [{seed_ci[0]:+.2f}, {seed_ci[1]:+.2f}])"
    return (
        f"{name} {paired['mean']:+.2f}{ci_text}{seed_text}, "
        f"better on {100 * paired['frac_tasks_better']:.0f}% of tasks"
    )


def offset_pre_texts(record: dict) -> list[str]:
    """``OFFSET - PRE`` of every setting of a results record that has both rows, formatted as
    :func:`format_paired` (with the interval over training seeds where there are several)."""
    return [format_paired(f"OFFSET - PRE ({setting})", paired) for setting, paired in offset_pre_pairs(record)]


def paired_lines(paired: list[dict]) -> list[str]:
    """``results.json``'s ``paired`` entries as text: per setting, the methods' comparisons and,
    on a line of their own, how much of the adaptation comes from data; each line is preceded by
    a blank one."""
    lines = []
    for setting in dict.fromkeys(p["setting"] for p in paired):
        for pairs, head in (
            (methods.pairs("paired"), "Paired over the target tasks"),
            (methods.pairs("from_data"), DATA_HEAD),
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


def _paper_text(paper: dict | None) -> str:
    if not paper:
        return "-"
    median = "-" if paper.get("median") is None else f"{paper['median']:.2f}"
    return f"{paper['mean']:.2f} +- {paper['std']:.2f} ({median})"


def _row_line(row: dict, paper: dict | None) -> str:
    worse = "-" if row["frac_worse_than_pre"] is None else f"{100 * row['frac_worse_than_pre']:.0f}%"
    ci = row["mean_ci95"]
    ci_text = "-" if ci is None else f"[{ci[0]:.2f}, {ci[1]:.2f}] ({row['n_train_seeds']} seeds)"
    return (
        f"| {row['setting']} | {row['method']} | {row['mean']:.2f} +- {row['std']:.2f} "
        f"({row['median']:.2f}) | {ci_text} | {_paper_text(paper)} | {worse} | {row['n_tasks']} x {row['n_seeds']} |"
    )


def episode_length_lines(record: dict) -> list[str]:
    """Per setting, the real and hallucinated episode lengths under the meta-policy."""
    lines = []
    for setting, lengths in record["episode_length_per_task"].items():
        real, imagined = np.asarray(lengths["real"]), np.asarray(lengths["imagined"])
        lines += [
            "",
            f"Episode length under the meta-policy ({setting}): real {real.mean():.1f}, "
            f"hallucinated {imagined.mean():.1f} (mean over target tasks; hallucinated / real "
            f"{imagined.mean() / max(real.mean(), 1e-9):.2f}; "
            f"per-task mean absolute gap {np.abs(real - imagined).mean():.1f})",
        ]
    return lines


def physics_lines(record: dict) -> list[str]:
    """The evaluation rows and the meta-training steps whose physics diverged, if any."""
    lines = []
    diverged_rows = [r for r in record["rows"] if r["diverged_steps"]]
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
    meta_train = record["physics"]["meta_train"]
    if meta_train and meta_train["diverged"]:
        lines += [
            "",
            f"**Physics diverged** in {meta_train['diverged']} of {meta_train['steps']} meta-training steps.",
        ]
    return lines


def markdown_table(record: dict, spec) -> str:
    """A results record (in the current shape, :mod:`mwcnp_jax.results.migrate`) as ``results.md``:
    the rows beside ``spec.paper``, then the episode lengths, paired differences, convergence,
    physics divergence and, where the record has them, the stages' wall times."""
    metric = record["metric"].replace("_", " ")
    lines = [
        f"# {record['env']}: {metric} on {len(record['target_task_ids'])} unseen target tasks",
        "",
        f"| setting | method | {metric}: mean +- std (median) | 95% CI of the mean over training seeds "
        "| paper | worse than PRE | tasks x seeds |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [_row_line(row, spec.paper.get(row["setting"], {}).get(row["method"])) for row in record["rows"]]
    lines += episode_length_lines(record)
    lines += paired_lines(record["paired"])
    lines += convergence_lines(record["convergence"], offset_pre_texts(record))
    lines += physics_lines(record)
    if "stage_seconds" in record:  # written by the run, after the record
        lines += [
            "",
            "Wall time per stage (s): "
            + ", ".join(f"{k} {v:.1f}" for k, v in record["stage_seconds"].items()),
        ]
    return "\n".join(lines) + "\n"
