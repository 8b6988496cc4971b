"""The CNP trained in float32 and in bfloat16 on a finished run's own dataset: validation NLL and
wall time of each, side by side in one process.

Both trainings are the pipeline's CNP stage (``mwcnp_jax.experiment.cnp_train.cnp_stage``: the run's CNP config, its
seeds, the same batches from the same keys), differing only in ``CNPConfig.compute_dtype``;
each writes its checkpoints into a scratch folder whose ``dataset`` links to the run's, so the
run itself is not touched. The question it answers: may bfloat16 be the GPU default, i.e. does
the final validation NLL stay within 1% of float32's?

    python -m benchmarks.cnp_precision RUN [--steps N] [--out DIR]

The record is ``DIR/cnp_precision_<run folder name>_<backend>.json``.

``--steps`` shortens both trainings (a multiple of the run's ``cnp.steps_per_chunk``).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from benchmarks import common
from mwcnp_jax.io import FileFormatError, read_json
from mwcnp_jax.pipeline import cnp_stage
from mwcnp_jax.runs import config_sections, run_seeds

DTYPES = ("float32", "bfloat16")


def train(run: Path, cnp_cfg, env, norml, seeds: tuple[int, ...], dtype: str) -> dict:
    """One CNP stage on the run's dataset in a scratch folder -> its history and wall time."""
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch)
        (out / "dataset").symlink_to((run / "dataset").resolve())
        start = time.perf_counter()
        _, history = cnp_stage(env, norml, dataclasses.replace(cnp_cfg, compute_dtype=dtype), out, seeds)
        seconds = time.perf_counter() - start
    final = history[-1]
    return {
        "compute_dtype": dtype,
        "seconds": seconds,
        "validation_nll": final["validation_nll"],
        "validation_termination_bce": final["validation_termination_bce"],
        "history": history,
    }


@common.entry_point
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", type=Path, help="a finished run folder with its dataset/")
    parser.add_argument("--steps", type=int, help="CNP steps per training (default: the run's)")
    parser.add_argument("--out", type=Path, default=common.DEFAULT_OUT)
    args = parser.parse_args(argv)
    try:
        config = read_json(args.run / "config.json", "run config")
    except (FileFormatError, OSError) as err:
        parser.exit(2, f"error: cannot read the config of run {args.run}: {err}\n")
    if not (args.run / "dataset").is_dir():
        parser.exit(2, f"error: {args.run} has no dataset/ folder to train on\n")
    sections = config_sections(config)
    env, norml, cnp_cfg = sections["env"], sections["norml"], sections["cnp"]
    if args.steps:
        if args.steps % cnp_cfg.steps_per_chunk:
            parser.exit(2, f"error: --steps must be a multiple of {cnp_cfg.steps_per_chunk}\n")
        cnp_cfg = dataclasses.replace(cnp_cfg, n_steps=args.steps)
    seeds = run_seeds(config)
    results = [train(args.run, cnp_cfg, env, norml, seeds, dtype) for dtype in DTYPES]
    f32, bf16 = (r["validation_nll"] for r in results)
    table = common.print_table(
        f"CNP of {args.run} ({cnp_cfg.n_steps} steps x {cnp_cfg.batch_tasks} tasks, {len(seeds)} seeds)",
        ["compute dtype", "validation NLL", "termination BCE", "wall (compile included)"],
        [
            [
                r["compute_dtype"],
                f"{r['validation_nll']:.4f}",
                f"{r['validation_termination_bce']:.4f}",
                common.fmt_s(r["seconds"]),
            ]
            for r in results
        ],
    )
    relative = (bf16 - f32) / abs(f32)
    record = {
        "run": str(args.run),
        "n_steps": cnp_cfg.n_steps,
        "seeds": list(seeds),
        "results": results,
        "nll_difference_bf16_minus_f32": bf16 - f32,
        "nll_relative_difference": relative,
        "table": table,
    }
    print(f"bf16 - f32 validation NLL: {bf16 - f32:+.4f} ({100 * relative:+.2f}% of |f32|)")
    common.write_record(args.out, f"cnp_precision_{args.run.resolve().name}", record, quick=False)


if __name__ == "__main__":
    main()
