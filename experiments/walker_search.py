"""A cheap search for a Walker NoRML config whose inner step carries task information:
``python -m experiments.walker_search --out DIR [--jobs N] [--only NAME ...]``.

Every candidate (:data:`CANDIDATES`: flags of ``python -m experiments.walker``) is trained and
evaluated at the search scale (:data:`SEARCH_SCALE`: horizon 200, 60 meta-iterations, 20 target
tasks, 2 evaluation seeds) into ``DIR/<name>``; up to ``--jobs`` candidates run at once, each in
its own process (on one GPU they share it). Each run then gets ``search.json``:

* ``returns``: every method's mean over the target tasks (``DATA``: the inner step without the
  offset);
* ``paired``: DATA - PRE, ORACLE - OFFSET, NORML-1 - OFFSET, MWCNP - NORML-1 per target task,
  with 95% intervals;
* ``offset_cos_meta_update``, ``inner_lr``: per policy layer, from the last diagnostics row of
  ``logs/meta_train.jsonl`` (:mod:`mwcnp_jax.diagnostics`).

``DIR/summary.md`` tabulates every finished candidate.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from experiments.cli import entry_point
from experiments.outer_search import SCALES
from mwcnp_jax.convergence import read_meta_train_log

SEARCH_SCALE = (
    *SCALES["walker"],  # the h200 preset, 20 target tasks, 2 evaluation seeds, a 1000-step CNP
    *("--norml.n-iterations", "60", "--meta-chunk-iterations", "20", "--cnp.steps-per-chunk", "500"),
)
FIXED_3E5 = ("--norml.inner-lr", "3e-5", "--norml.no-learn-inner-lr")
CANDIDATES: dict[str, tuple[str, ...]] = {
    "learned_offset": (),  # the horizon-200 config of the committed run
    "learned_no_offset": ("--norml.no-use-offset",),
    "learned_offset_lr_0.1": ("--norml.offset-lr-scale", "0.1"),
    "fixed_3e-5_offset": FIXED_3E5,
    "fixed_3e-5_no_offset": (*FIXED_3E5, "--norml.no-use-offset"),
    "fixed_3e-5_offset_lr_0.1": (*FIXED_3E5, "--norml.offset-lr-scale", "0.1"),
}


def last_diagnostics(out: Path) -> dict:
    """The last per-iteration diagnostics row of a run's ``logs/meta_train.jsonl`` (first seed)."""
    return read_meta_train_log(out)[0][-1]


def by_group(row: dict, quantity: str) -> dict[str, float]:
    prefix = quantity + "/"
    return {k.removeprefix(prefix): v for k, v in row.items() if k.startswith(prefix)}


def analyse(cfg) -> dict:
    """The finished run of ``cfg`` -> its ``search.json`` record."""
    from mwcnp_jax import methods
    from mwcnp_jax.results.stats import paired_difference

    out = Path(cfg.out)
    record = json.loads((out / "results.json").read_text())
    per_task = {row["method"]: np.asarray(row["per_task"]) for row in record["rows"]}
    paired = {
        f"{a} - {b}": paired_difference(per_task[a], per_task[b], cfg.spec.metric)
        for a, b in (*methods.pairs("from_data"), ("NORML-1", "OFFSET"), ("MWCNP", "NORML-1"))
    }
    diagnostics = last_diagnostics(out)
    return {
        "returns": {method: float(values.mean()) for method, values in per_task.items()},
        "paired": paired,
        "diagnostics_iteration": diagnostics["iteration"],
        "offset_cos_meta_update": by_group(diagnostics, "offset_cos_meta_update"),
        "inner_lr": {
            q: by_group(diagnostics, f"inner_lr_{q}") for q in ("mean", "min", "max", "frac_negative")
        },
        "stage_seconds": record["stage_seconds"],
    }


def run_candidate(name: str, out: Path, extra: Sequence[str]) -> None:
    """Train, evaluate and analyse one candidate in this process."""
    from experiments.cli import parse_config, run_main
    from experiments.walker import PRESETS
    from mwcnp_jax.pipeline import run_experiment

    flags = [*SEARCH_SCALE, *CANDIDATES[name], *extra, "--out", str(out / name)]
    cfg = parse_config(PRESETS, flags, prog=f"walker_search {name}")

    def run():
        if not (Path(cfg.out) / "results.json").exists():
            run_experiment(cfg)
        record = {"candidate": name, "flags": flags[:-2], **analyse(cfg)}
        (Path(cfg.out) / "search.json").write_text(json.dumps(record, indent=1))

    run_main(cfg, run)


def _values(statistic: dict | float) -> list[float]:
    """A per-layer statistic's values (a dict per layer, or one number)."""
    return list(statistic.values()) if isinstance(statistic, dict) else [statistic]


def summary_table(out: Path) -> str:
    lines = [
        "| candidate | PRE | OFFSET | DATA | NORML-1 | MWCNP | ORACLE | DATA - PRE | ORACLE - OFFSET "
        "| cos(e, theta - theta_0) per layer | inner rates min to max, largest share < 0 |",
        "|---|" + "---|" * 10,
    ]
    for name in CANDIDATES:
        path = out / name / "search.json"
        if not path.exists():
            continue
        record = json.loads(path.read_text())
        r, p = record["returns"], record["paired"]
        interval = lambda d: f"{d['mean']:+.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}]"
        # Records written before the per-layer diagnostics hold one number per quantity under
        # older keys ("offset": {"cos_per_leaf"}, scalar inner-rate statistics).
        cosines = list(
            record.get("offset_cos_meta_update", record.get("offset", {}).get("cos_per_leaf", {})).values()
        )
        cos = f"{min(cosines):.2f} to {max(cosines):.2f}" if cosines else "-"
        lr = {q: _values(v) for q, v in record["inner_lr"].items()}
        lr_text = f"{min(lr['min']):.2g} to {max(lr['max']):.2g}, {max(lr['frac_negative']):.2f}"
        methods = " | ".join(f"{r[m]:.1f}" for m in ("PRE", "OFFSET", "DATA", "NORML-1", "MWCNP", "ORACLE"))
        lines.append(
            f"| {name} | {methods} | {interval(p['DATA - PRE'])} | {interval(p['ORACLE - OFFSET'])} "
            f"| {cos} | {lr_text} |"
        )
    return "\n".join(lines) + "\n"


@entry_point
def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.walker_search", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--jobs", type=int, default=1, help="candidates run at once, each its own process")
    parser.add_argument("--only", nargs="+", choices=list(CANDIDATES), default=list(CANDIDATES))
    parser.add_argument("--candidate", choices=list(CANDIDATES), help=argparse.SUPPRESS)
    args, extra = parser.parse_known_args(argv)
    if args.candidate:
        return run_candidate(args.candidate, args.out, extra)
    if args.jobs <= 0:
        parser.error(f"--jobs must be positive, got {args.jobs}")
    args.out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, XLA_PYTHON_CLIENT_MEM_FRACTION=f"{0.9 / args.jobs:.3f}")
    pending, failed = list(args.only), list[str]()
    running: list[tuple[str, subprocess.Popen]] = []
    while pending or running:
        while pending and len(running) < args.jobs:
            name = pending.pop(0)
            log = (args.out / f"{name}.log").open("w")
            command = [
                sys.executable,
                "-m",
                "experiments.walker_search",
                "--out",
                str(args.out),
                "--candidate",
                name,
                *extra,
            ]
            running.append((name, subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env)))
        name, process = running.pop(0)
        if process.wait():
            failed.append(name)
        print(f"{name}: exit {process.returncode}", flush=True)
    (args.out / "summary.md").write_text(summary_table(args.out))
    print(summary_table(args.out))
    if failed:
        raise SystemExit(f"failed: {', '.join(failed)} (see {args.out}/<name>.log)")


if __name__ == "__main__":
    main()
