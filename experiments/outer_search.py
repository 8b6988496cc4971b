"""A small search for the outer update of one environment's meta-training:
``python -m experiments.outer_search ENV --out DIR [--only NAME ...] [--iterations N] [--seeds S]``.

Every candidate of :data:`CANDIDATES` ``[ENV]`` (flags of ``python -m experiments.ENV``: the outer
epochs, learning rate, minibatches, exploration) runs the whole experiment at the search scale
(:data:`SCALES`: the base preset, fewer iterations, a small CNP training and evaluation) into
``DIR/<name>``, one after another, each in its own process; a candidate whose ``results.json``
exists is not run again. ``DIR/summary.md`` and ``DIR/summary.json`` then hold, per candidate:

* the post-update return of meta-training at its end (mean over the last tenth of the
  iterations, per training seed) and its slope over the last fifth (``rising`` when the return
  still grows by more than 1% of its level over that fifth);
* every method's mean over the target tasks and seeds in the first setting of the evaluation.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import IO

import numpy as np

from experiments.cli import entry_point
from mwcnp_jax.convergence import read_meta_train_log

SCALES: dict[str, tuple[str, ...]] = {
    "point": ("--preset", "paper", "--cnp.n-steps", "1000", "--cnp.steps-per-chunk", "500"),
    "cartpole": (
        "--preset",
        "paper",
        "--cnp.n-steps",
        "500",
        "--cnp.steps-per-chunk",
        "250",
        "--eval.n-seeds",
        "1",
    ),
    "walker": (
        "--preset",
        "h200",
        "--env.num-target-tasks",
        "20",
        "--eval.n-seeds",
        "2",
        "--cnp.n-steps",
        "1000",
    ),
}
"""Per environment: the flags that set the search scale (iterations and seeds come from
``--iterations`` and ``--seeds``)."""

DEFAULT_ITERATIONS = {"point": 1000, "cartpole": 200, "walker": 100}

CANDIDATES: dict[str, dict[str, tuple[str, ...]]] = {
    "point": {
        "reference": (),
        "k1_constant": ("--norml.lr-schedule", "constant"),
        "k5_lr1.2e-3": ("--norml.outer-epochs", "5", "--norml.outer-lr", "1.2e-3"),
        "k5_kl0.01": ("--norml.outer-epochs", "5", "--norml.target-kl", "0.01"),
        "k3_lr2e-3": ("--norml.outer-epochs", "3", "--norml.outer-lr", "2e-3"),
        "k5_lr6e-4": ("--norml.outer-epochs", "5", "--norml.outer-lr", "6e-4"),
    },
    "cartpole": {
        "reference": (),
        "k1_lr3e-3": ("--norml.outer-lr", "3e-3"),
        "k5": ("--norml.outer-epochs", "5"),
        "k5_lr1e-3": ("--norml.outer-epochs", "5", "--norml.outer-lr", "1e-3"),
        "k5_lr3e-3": ("--norml.outer-epochs", "5", "--norml.outer-lr", "3e-3"),
        "k5_mb2_lr1e-3": (
            "--norml.outer-epochs",
            "5",
            "--norml.outer-minibatches",
            "2",
            "--norml.outer-lr",
            "1e-3",
        ),
        "k5_lr1e-3_std-2": (
            "--norml.outer-epochs",
            "5",
            "--norml.outer-lr",
            "1e-3",
            "--norml.log-std-init",
            "-2.0",
        ),
    },
    "walker": {
        "reference": (),
        "k3": ("--norml.outer-epochs", "3"),
        "k3_mb4": ("--norml.outer-epochs", "3", "--norml.outer-minibatches", "4"),
    },
}


def learning_curve_end(rows: list[dict], metric: str = "post_update_return") -> dict[str, dict]:
    """Per training seed: the mean of ``metric`` over the last tenth of the logged iterations and
    its least-squares slope over the last fifth, times that fifth's length (the rise over it)."""
    out = {}
    for seed in sorted({row["seed"] for row in rows}):
        mine = sorted((row["iteration"], row[metric]) for row in rows if row["seed"] == seed)
        iterations, values = (np.asarray(v, float) for v in zip(*mine, strict=True))
        tenth, fifth = max(1, len(values) // 10), max(2, len(values) // 5)
        slope = np.polyfit(iterations[-fifth:], values[-fifth:], 1)[0]
        end = float(values[-tenth:].mean())
        rise = float(slope * (iterations[-1] - iterations[-fifth]))
        out[str(seed)] = {"end": end, "rise_last_fifth": rise, "rising": rise > 0.01 * abs(end)}
    return out


def method_means(run: Path) -> dict[str, float]:
    """Every method's mean in the first setting of a run's ``results.json``."""
    rows = json.loads((run / "results.json").read_text())["rows"]
    first = rows[0]["setting"]
    return {row["method"]: float(row["mean"]) for row in rows if row["setting"] == first}


def summarise(out: Path, names: Sequence[str], flags: dict[str, tuple[str, ...]]) -> dict:
    """The record of every finished candidate in ``out``."""
    record = {}
    for name in names:
        run = out / name
        if not (run / "results.json").exists():
            continue
        record[name] = {
            "flags": list(flags[name]),
            "meta_train_end": learning_curve_end(read_meta_train_log(run)[0]),
            "methods": method_means(run),
        }
    return record


def summary_table(record: dict) -> str:
    methods = ("PRE", "OFFSET", "DATA", "NORML-1", "MWCNP", "ORACLE")
    lines = [
        "| candidate | flags | post-update return at the end, per seed (rising?) | "
        + " | ".join(methods)
        + " |",
        "|---|---|---|" + "---|" * len(methods),
    ]
    for name, entry in record.items():
        ends = ", ".join(
            f"{seed['end']:.1f}{' (rising)' if seed['rising'] else ''}"
            for seed in entry["meta_train_end"].values()
        )
        values = " | ".join(f"{entry['methods'][m]:.2f}" if m in entry["methods"] else "-" for m in methods)
        lines.append(f"| {name} | `{' '.join(entry['flags']) or '(preset)'}` | {ends} | {values} |")
    return "\n".join(lines) + "\n"


def run_candidate(command: list[str], log: IO[str]) -> int:
    """Run one candidate's experiment, its output appended to ``log``; on Ctrl-C (or the SIGINT a
    budgeted caller sends) the experiment is stopped the same way, so that it keeps its finished
    chunks and the next search resumes it, and the search exits with status 130."""
    child = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    try:
        return child.wait()
    except KeyboardInterrupt:
        child.send_signal(signal.SIGINT)
        child.wait()
        print("error: interrupted; run the same command again to resume", file=sys.stderr)
        raise SystemExit(130) from None


@entry_point
def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.outer_search", description=__doc__.split("\n")[0]
    )
    parser.add_argument("env", choices=list(CANDIDATES))
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--only", nargs="+", default=None, help="candidates to run (default: all)")
    parser.add_argument("--iterations", type=int, default=None, help="meta-iterations per candidate")
    parser.add_argument("--seeds", type=int, default=2, help="training seeds per candidate")
    parser.add_argument(
        "--summarise", action="store_true", help="only write the summary of finished candidates"
    )
    args, extra = parser.parse_known_args(argv)
    candidates = CANDIDATES[args.env]
    names = args.only or list(candidates)
    unknown = [name for name in names if name not in candidates]
    if unknown:
        parser.error(f"unknown candidate {unknown[0]!r} for {args.env}; choose from {', '.join(candidates)}")
    iterations = args.iterations or DEFAULT_ITERATIONS[args.env]
    if iterations <= 0 or args.seeds <= 0:
        parser.error("--iterations and --seeds must be positive")
    chunk = max(d for d in range(1, min(iterations, 100) + 1) if iterations % d == 0)
    scale = (
        *SCALES[args.env],
        *("--norml.n-iterations", str(iterations), "--meta-chunk-iterations", str(chunk)),
        *("--seeds", str(args.seeds)),
    )
    args.out.mkdir(parents=True, exist_ok=True)
    failed = []
    for name in [] if args.summarise else names:
        run = args.out / name
        if (run / "results.json").exists():
            continue
        command = [sys.executable, "-m", f"experiments.{args.env}", *scale, *candidates[name], *extra]
        with (args.out / f"{name}.log").open("a") as log:
            code = run_candidate([*command, "--out", str(run)], log)
        print(f"{name}: exit {code}", flush=True)
        if code:
            failed.append(name)
    record = summarise(args.out, names, candidates)
    (args.out / "summary.json").write_text(json.dumps({"scale": list(scale), "candidates": record}, indent=1))
    (args.out / "summary.md").write_text(summary_table(record))
    print(summary_table(record))
    if failed:
        raise SystemExit(f"failed: {', '.join(failed)} (see {args.out}/<name>.log)")


if __name__ == "__main__":
    main()
