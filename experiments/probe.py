"""Did meta-training stop short? The returns of the meta-policy extrapolated along its meta-update.

    python -m experiments.probe RUN [--scales 1 1.5 2 3] [--tasks 5] [--rollouts 10] [--seeds S ...]
                                    [--backend auto] [--key 0]

For each training seed of the finished run in ``RUN`` (``--seeds``: some of them) and each scale
``k`` of ``--scales``, the unadapted policy ``theta_0 + k (theta - theta_0)`` (``theta_0``: the
parameters meta-training started from, rebuilt from the training seed) and ``theta + e`` are
scored on ``--tasks`` target tasks spread over the run's, ``--rollouts`` real rollouts each, in
the experiment's metric (:mod:`mwcnp_jax.probe`). Prints the table and writes it to
``RUN/probe/probe.json`` and ``RUN/probe/probe.md``. ``--backend`` picks the Walker's physics
engine (a run trained on Warp is probed on the CPU with ``auto``).
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace

from experiments.cli import EXPERIMENTS, entry_point, fail, run_main
from mwcnp_jax.io import FileFormatError, atomic_write_json, atomic_write_text, read_json
from mwcnp_jax.probe import DEFAULT_SCALES


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m experiments.probe", description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a finished run folder (with its checkpoints/)")
    parser.add_argument(
        "--scales", type=float, nargs="+", default=list(DEFAULT_SCALES), help="must include 1"
    )
    parser.add_argument("--tasks", type=int, default=5, help="target tasks, spread over the run's")
    parser.add_argument("--rollouts", type=int, default=10, help="real rollouts per task and policy")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default: all)")
    parser.add_argument("--backend", default=None, help="the Walker's physics engine (env.backend)")
    parser.add_argument("--key", type=int, default=0, help="seed of the rollout keys")
    args = parser.parse_args(argv)
    if args.tasks <= 0 or args.rollouts <= 0:
        fail("--tasks and --rollouts must be positive", status=2)
    if 1.0 not in args.scales:
        fail("--scales must include 1 (the meta-policy itself)", status=2)
    return args


@entry_point
def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv)
    try:
        record = read_json(args.run / "config.json", "run config")
        env_name, prng_impl = record["env"]["name"], record.get("prng_impl", "rbg")
        first, count = record["seed"], record["seeds"]
    except (FileFormatError, OSError, KeyError, TypeError) as err:
        fail(f"cannot read the config of run {args.run}: {err}")
    if env_name not in EXPERIMENTS:
        fail(f"run {args.run} is of an unknown environment {env_name!r}")
    if args.backend is not None and "backend" not in record["env"]:
        fail(f"--backend: the {env_name} environment has a single physics engine", status=2)
    run_seeds = list(range(first, first + count))
    chosen = run_seeds if args.seeds is None else args.seeds
    missing = [s for s in chosen if s not in run_seeds]
    if missing:
        fail(
            f"--seeds {' '.join(map(str, missing))}: run {args.run} trained seeds {first}..{first + count - 1}",
            status=2,
        )
    metric = importlib.import_module(f"experiments.{env_name}").SPEC.metric

    def run_probe() -> None:
        import jax

        from mwcnp_jax import provenance
        from mwcnp_jax.pipeline import physics_backend
        from mwcnp_jax.probe import initial_policies, probe, probe_markdown
        from mwcnp_jax.runs import load_run

        overrides = {} if args.backend is None else {"backend": args.backend}
        run = load_run(args.run, overrides)
        initial = initial_policies(run.env, run.norml, run.cnp.cfg, tuple(run_seeds))
        result = probe(
            run,
            metric,
            initial,
            [run_seeds.index(s) for s in chosen],
            args.scales,
            args.tasks,
            args.rollouts,
            jax.random.PRNGKey(args.key),
        )
        result["run"] = str(args.run)
        result["physics_backend"] = physics_backend(run.env)  # None for a single-engine env
        result["git"] = provenance.git_commit()
        result["command"] = "python -m experiments.probe " + " ".join(argv_text(args))
        text = probe_markdown(result, str(args.run))
        out = args.run / "probe"
        out.mkdir(exist_ok=True)
        atomic_write_json(out / "probe.json", result)
        atomic_write_text(out / "probe.md", text)
        print(text.rstrip())
        print(f"\nWritten to {out.resolve()}")

    run_main(SimpleNamespace(prng_impl=prng_impl), run_probe)  # the run's PRNG: its theta_0


def argv_text(args: argparse.Namespace) -> list[str]:
    """The probe's command line, every option spelled out."""
    parts = [str(args.run), "--scales", *(f"{k:g}" for k in args.scales)]
    parts += ["--tasks", str(args.tasks), "--rollouts", str(args.rollouts)]
    if args.seeds is not None:
        parts += ["--seeds", *map(str, args.seeds)]
    if args.backend is not None:
        parts += ["--backend", args.backend]
    return [*parts, "--key", str(args.key)]


if __name__ == "__main__":
    main()
