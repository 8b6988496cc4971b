"""Meta-training curves of several runs side by side:
``python -m experiments.learning_curves RUN [RUN ...] --out FILE.png [--labels A B ...]``.

Each run's post-update return (``logs/meta_train.jsonl``, or the reduced
``logs/learning_curve.jsonl`` where only that is kept) is drawn per training seed (thin) and as
the mean over its seeds (thick), against environment steps: the iteration times the real
transitions one iteration of one seed steps (``real_steps`` of the chunk rows; the iteration
itself where a run has no chunk rows).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from experiments.cli import entry_point
from mwcnp_jax.convergence import read_meta_train_log


def steps_per_iteration(run: Path, chunks: list[dict], seeds: int) -> float | None:
    """Real environment steps of one iteration of one seed, from the chunk rows; None without."""
    if not chunks or "real_steps" not in chunks[0]:
        return None
    chunk_iterations = json.loads((run / "config.json").read_text())["meta_chunk_iterations"]
    return float(np.mean([c["real_steps"] for c in chunks])) / (chunk_iterations * seeds)


def curves(rows: list[dict], metric: str) -> tuple[np.ndarray, np.ndarray]:
    """-> ``(iterations [n], values [seeds, n])`` of the iterations every seed logged."""
    seeds = sorted({r["seed"] for r in rows})
    iterations = sorted({r["iteration"] for r in rows if r["seed"] == seeds[0]})
    table = {(r["seed"], r["iteration"]): r[metric] for r in rows}
    kept = [i for i in iterations if all((s, i) in table for s in seeds)]
    return np.asarray(kept), np.asarray([[table[(s, i)] for i in kept] for s in seeds])


@entry_point
def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.learning_curves", description=__doc__.split("\n")[0]
    )
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="the PNG file to write")
    parser.add_argument("--labels", nargs="+", default=None)
    parser.add_argument("--metric", default="post_update_return")
    args = parser.parse_args(argv)
    labels = args.labels or [run.name for run in args.runs]
    if len(labels) != len(args.runs):
        parser.error(f"--labels names {len(labels)} runs, {len(args.runs)} given")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4))
    per_step = []
    for color, (run, label) in enumerate(zip(args.runs, labels, strict=True)):
        try:
            rows, chunks = read_meta_train_log(run)
            iterations, values = curves(rows, args.metric)
        except (OSError, KeyError, ValueError) as err:
            sys.exit(f"error: cannot read the meta-training log of {run}: {err}")
        scale = steps_per_iteration(run, chunks, values.shape[0])
        per_step.append(scale)
        x = iterations * (scale or 1.0)
        for seed_values in values:
            ax.plot(x, seed_values, color=f"C{color}", alpha=0.25, linewidth=0.8)
        ax.plot(x, values.mean(0), color=f"C{color}", linewidth=2, label=f"{label} ({values.shape[0]} seeds)")
    ax.set_xlabel("environment steps per seed" if all(per_step) else "meta-iteration")
    ax.set_ylabel(args.metric.replace("_", " "))
    ax.legend()
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    partial = args.out.with_suffix(".partial.png")
    fig.savefig(partial, dpi=110)
    partial.replace(args.out)
    print(args.out)


if __name__ == "__main__":
    main()
