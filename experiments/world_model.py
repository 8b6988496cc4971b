"""The world-model report of a finished run: how well its CNP predicts real rollouts of the
meta-policy, one and many steps ahead, and how long its imagined episodes last.

    python -m experiments.world_model RUN [--tasks N] [--rollouts 8] [--noises 1 0.5 0.25 0]
                                          [--clip 0] [--context N] [--out RUN/world_model]

For each trained seed of RUN and each of its first ``--tasks`` target tasks, the CNP is
conditioned as in the evaluation (on one real rollout's first ``--context`` transitions; by
default the experiment's first setting's), then ``--rollouts`` fresh real episodes of the
meta-policy are predicted (``mwcnp_jax.world_model.measure_task``): the open-loop ``k``-step
error for ``k`` in 1, 5, 20, 100 (capped at the horizon) per observation group, following the
predicted mean and sampling it at the first of ``--noises``; the one-step NLL; the share of real
next observations inside the 68% and 95% predicted intervals, and the noise scale that would make
them exact; and as many episodes imagined at each of ``--noises`` (imagined observations clipped
to the dataset's mean +- ``--clip`` standard deviations; 0: not clipped) against the real
episodes' lengths. Writes ``world_model.json``, ``world_model.md``, ``error_vs_k.png`` and
``episode_lengths.png`` into ``--out``, replacing a previous report only once the new one is whole.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shlex
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from experiments.cli import EXPERIMENTS, close_progress_bars, default_prng, entry_point, fail

FILES = ("world_model.json", "world_model.md", "error_vs_k.png", "episode_lengths.png")
LENGTH_BINS = 20


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.world_model", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("run", type=Path, help="a finished run folder (config.json, checkpoints/)")
    parser.add_argument("--tasks", type=int, default=None, help="first target tasks to use (default all)")
    parser.add_argument("--rollouts", type=int, default=8, help="fresh real and imagined episodes per task")
    parser.add_argument(
        "--noises",
        type=float,
        nargs="+",
        default=None,
        help="imagination noises (default: the run's, 0.5, 0.25, 0)",
    )
    parser.add_argument(
        "--clip", type=float, default=0.0, help="clip imagined observations to mean +- CLIP std (0: off)"
    )
    parser.add_argument("--context", type=int, default=None, help="real transitions conditioning the CNP")
    parser.add_argument(
        "--stride", type=int, default=None, help="steps between open-loop starts (default horizon/50)"
    )
    parser.add_argument("--tasks-per-batch", type=int, default=5, help="target tasks per compiled call")
    parser.add_argument("--seed", type=int, default=0, help="seed of the report's random draws")
    parser.add_argument(
        "--backend",
        default=None,
        help="the Walker's physics engine (env.backend), e.g. mujoco for a run trained on warp",
    )
    parser.add_argument("--out", type=Path, default=None, help="report folder (default RUN/world_model)")
    args = parser.parse_args(argv)
    for name in ("tasks", "rollouts", "context", "stride", "tasks_per_batch"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            parser.error(f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.clip < 0 or any(n < 0 for n in args.noises or ()):
        parser.error("--clip and --noises must be non-negative")
    return args


def default_context(env_name: str) -> int | None:
    """The real transitions the experiment's first setting conditions on (None: the whole rollout)."""
    if env_name not in EXPERIMENTS:
        return None
    spec = importlib.import_module(f"experiments.{env_name}").SPEC
    return spec.settings[0].n_context_transitions


def measure(run, args, ks: tuple[int, ...], noises: tuple[float, ...], context: int | None):
    """The measures of every seed and task -> TaskMeasures of numpy arrays ``[seeds, tasks, ...]``."""
    import jax
    import jax.numpy as jnp
    from tqdm.auto import tqdm

    from mwcnp_jax.world_model import TaskMeasures, measure_task

    env = run.env
    horizon = env.horizon
    stride = args.stride or max(1, horizon // 50)
    starts = jnp.arange(0, horizon, stride)
    ids = np.asarray(env.target_task_ids[: args.tasks])
    per_batch = min(args.tasks_per_batch, len(ids))
    key = jax.random.PRNGKey(args.seed)

    def one(meta_params, model, params, task_id):
        k = jax.random.fold_in(key, task_id)
        return measure_task(
            env,
            run.norml,
            run.cnp,
            meta_params,
            model,
            params,
            k,
            args.rollouts,
            starts,
            ks,
            jnp.asarray(noises),
            context,
            args.clip,
        )

    per_seed = jax.vmap(one, in_axes=(None, None, 0, 0))  # over tasks
    batched = jax.jit(jax.vmap(per_seed, in_axes=(0, 0, None, None)))  # over seeds
    parts = []
    for first in tqdm(range(0, len(ids), per_batch), desc="world model", unit="batch"):
        batch = ids[first : first + per_batch]
        padded = np.concatenate([batch, np.repeat(batch[-1:], per_batch - len(batch))])
        params = env.task_params(jnp.asarray(padded))
        out = jax.device_get(batched(run.meta_params, run.cnp_model, params, jnp.asarray(padded)))
        parts.append(TaskMeasures._make(x[:, : len(batch)] for x in out))
    return TaskMeasures._make(np.concatenate(xs, axis=1) for xs in zip(*parts, strict=True)), ids


def histogram(lengths: np.ndarray, horizon: int) -> dict:
    """Counts of ``lengths`` in :data:`LENGTH_BINS` equal bins over ``[0, horizon]``."""
    counts, edges = np.histogram(lengths, bins=LENGTH_BINS, range=(0, horizon))
    return {"edges": [float(e) for e in edges], "counts": [int(c) for c in counts]}


def _floats(values) -> list:
    return [None if not np.isfinite(v) else round(float(v), 6) for v in values]


def held_out_coverage(z: np.ndarray, valid: np.ndarray, keep: np.ndarray) -> dict | None:
    """The 95% scale fitted on the even-numbered target tasks (axis 1 of ``z [seeds, tasks, ...]``)
    and the coverage of the odd-numbered ones with the predicted std so scaled (None for one task)."""
    from mwcnp_jax.world_model import coverage, fitted_noise_scale

    if z.shape[1] < 2:
        return None
    scale = fitted_noise_scale(z[:, ::2], valid[:, ::2], keep)
    return {"scale": scale, **coverage(z[:, 1::2] / scale, valid[:, 1::2], keep)}


def summarise(measures, run, ids, ks, noises, context, args) -> dict:
    """The report's record (JSON-ready)."""
    from mwcnp_jax.world_model import coverage, fitted_noise_scale, group_errors, obs_groups

    env = run.env
    keep = np.asarray(run.cnp_model.normalizer.delta_std[0] > 1e-6)
    groups = {
        name: tuple(d for d in dims if keep[d])
        for name, dims in obs_groups(env.name, env.obs_dim).items()
        if any(keep[d] for d in dims)
    }
    every = {**groups, "all": tuple(int(d) for d in np.nonzero(keep)[0])}
    errors = {
        kind: {
            group: {stat: _floats(values) for stat, values in stats.items()}
            for group, stats in group_errors(measures.error[:, :, i], measures.valid, every).items()
        }
        for i, kind in enumerate(("mean", "sampled"))
    }
    valid = measures.step_valid
    nll_mask = valid[..., None] & keep
    nll = {
        name: float(measures.nll[..., list(dims)][nll_mask[..., list(dims)]].mean())
        for name, dims in every.items()
    }
    calibration = {name: coverage(measures.z, valid, keep, dims) for name, dims in groups.items()}
    calibration["all"] = coverage(measures.z, valid, keep)
    real = measures.real_length
    imagined = {
        f"{noise:g}": {
            "mean": float(measures.imagined_length[:, :, j].mean()),
            "median": float(np.median(measures.imagined_length[:, :, j])),
            "ratio_to_real": float(measures.imagined_length[:, :, j].mean() / real.mean()),
            "per_seed_mean": _floats(measures.imagined_length[:, :, j].mean((1, 2))),
            "histogram": histogram(measures.imagined_length[:, :, j], env.horizon),
        }
        for j, noise in enumerate(noises)
    }
    return {
        "run": str(args.run),
        "env": env.name,
        "horizon": env.horizon,
        "seeds": int(measures.real_length.shape[0]),
        "target_task_ids": [int(i) for i in ids],
        "rollouts_per_task": args.rollouts,
        "context_transitions": context,
        "clip_std": args.clip,
        "noises": list(noises),
        "ks": list(ks),
        "open_loop_error": errors,
        "open_loop_samples": [int(n) for n in measures.valid.reshape(-1, len(ks)).sum(0)],
        "one_step_nll": nll,
        "coverage": calibration,
        "fitted_noise_scale": {
            name: fitted_noise_scale(measures.z, valid, keep, name) for name in ("68%", "95%")
        },
        "held_out_coverage_at_fitted_scale": held_out_coverage(measures.z, valid, keep),
        "episode_length": {
            "real": {
                "mean": float(real.mean()),
                "median": float(np.median(real)),
                "per_seed_mean": _floats(real.mean((1, 2))),
                "histogram": histogram(real, env.horizon),
            },
            "imagined": imagined,
        },
    }


def markdown(record: dict) -> str:
    ks = record["ks"]
    lines = [
        f"# World model: {record['env']}, {record['run']}",
        "",
        f"{record['seeds']} trained seed(s) x {len(record['target_task_ids'])} target tasks x "
        f"{record['rollouts_per_task']} fresh real episodes; context "
        f"{record['context_transitions'] or 'the whole rollout'} real transitions; imagined observations "
        + (
            f"clipped to the data's mean +- {record['clip_std']:g} std"
            if record["clip_std"]
            else "not clipped"
        )
        + ".",
        "",
        "Open-loop k-step error along the real episodes, with their actions, in units of the "
        "dataset's observation std: the median over the predictions of their RMS over the group's "
        "components, and in brackets the RMS over all predictions (dominated by the few that run "
        "away; '-': none finite, or no real episode that long). "
        f"Predictions per k: {', '.join(map(str, record['open_loop_samples']))}.",
    ]
    fmt = lambda v: "-" if v is None else f"{v:.3g}"
    for kind, title in (
        ("mean", "following the predicted mean"),
        ("sampled", f"sampling at noise {record['noises'][0]:g}"),
    ):
        lines += ["", f"| {title} | " + " | ".join(f"k={k}" for k in ks) + " |", "|---|" + "---|" * len(ks)]
        for group, stats in record["open_loop_error"][kind].items():
            cells = [f"{fmt(m)} ({fmt(r)})" for m, r in zip(stats["median"], stats["rms"], strict=True)]
            lines.append(f"| {group} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "One step, teacher-forced: NLL (standardised units, per component) and the share of real "
        "next observations inside the predicted intervals (nominal 68.3% and 95.0%):",
        "",
        "| group | NLL | 68% interval | 95% interval |",
        "|---|---|---|---|",
    ]
    for group, cover in record["coverage"].items():
        lines.append(
            f"| {group} | {record['one_step_nll'][group]:.3f} | {100 * cover['68%']:.1f}% | {100 * cover['95%']:.1f}% |"
        )
    fitted = record["fitted_noise_scale"]
    lengths = record["episode_length"]
    lines += [
        "",
        f"Noise scale that makes the one-step intervals exact: {fitted['95%']:.3f} (95%), {fitted['68%']:.3f} (68%).",
    ]
    held_out = record["held_out_coverage_at_fitted_scale"]
    if held_out:
        lines.append(
            f"The 95% scale fitted on the even-numbered target tasks, {held_out['scale']:.3f}, covers "
            f"{100 * held_out['68%']:.1f}% (68%) and {100 * held_out['95%']:.1f}% (95%) of the odd-numbered ones."
        )
    lines += [
        "",
        f"Episode length: real {lengths['real']['mean']:.1f} (median {lengths['real']['median']:.0f}).",
        "",
        "| imagination noise | imagined mean | median | imagined / real |",
        "|---|---|---|---|",
    ]
    for noise, row in lengths["imagined"].items():
        lines.append(f"| {noise} | {row['mean']:.1f} | {row['median']:.0f} | {row['ratio_to_real']:.2f} |")
    lines += ["", f"Command: `{record['command']}`; {record['seconds']:.0f} s on {record['machine']}.", ""]
    return "\n".join(lines)


def figures(record: dict, folder: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = record["ks"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, kind in zip(axes, ("mean", "sampled"), strict=True):
        for group, stats in record["open_loop_error"][kind].items():
            ax.plot(ks, [np.nan if v is None else v for v in stats["median"]], marker="o", label=group)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("k (steps predicted open-loop)")
        noise = record["noises"][0]
        ax.set_title("following the mean" if kind == "mean" else f"sampled (noise {noise:g})")
    axes[0].set_ylabel("median RMS error / dataset std")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{record['env']}: k-step prediction error")
    fig.tight_layout()
    fig.savefig(folder / "error_vs_k.png", dpi=80)
    plt.close(fig)

    lengths = record["episode_length"]
    edges = np.asarray(lengths["real"]["histogram"]["edges"])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.stairs(
        lengths["real"]["histogram"]["counts"],
        edges,
        label=f"real ({lengths['real']['mean']:.1f})",
        linewidth=2,
    )
    for noise, row in lengths["imagined"].items():
        ax.stairs(row["histogram"]["counts"], edges, label=f"imagined, noise {noise} ({row['mean']:.1f})")
    ax.set_xlabel("episode length (steps)")
    ax.set_ylabel("episodes")
    ax.set_title(f"{record['env']}: real and imagined episode lengths")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(folder / "episode_lengths.png", dpi=80)
    plt.close(fig)


def write_report(record: dict, out: Path) -> None:
    """Write the report's files into a fresh folder beside ``out``, then move it into place."""
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        (staging / "world_model.json").write_text(json.dumps(record, indent=1) + "\n")
        (staging / "world_model.md").write_text(markdown(record))
        figures(record, staging)
        os.chmod(staging, 0o755)
        old = None
        if out.exists():
            old = out.parent / f".{out.name}.old"
            shutil.rmtree(old, ignore_errors=True)
            out.rename(old)
        staging.rename(out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``; the platform's processor elsewhere)."""
    import platform

    try:
        with open("/proc/cpuinfo") as info:
            names = [line.split(":", 1)[1].strip() for line in info if line.startswith("model name")]
    except OSError:
        names = []
    return names[0] if names else platform.processor()


def machine() -> str:
    import jax

    return f"{jax.devices()[0].platform} ({cpu_name()}, {os.cpu_count()} cores), jax {jax.__version__}"


def open_run(path: Path, config: dict, backend: str | None):
    """:func:`mwcnp_jax.runs.load_run` of ``path`` (its ``config.json`` read as ``config``),
    with the Walker's physics engine ``env.backend`` replaced by ``backend`` where given (the
    same trained models, stepped by another engine)."""
    from mwcnp_jax.cnp import CNP
    from mwcnp_jax.runs import Run, config_sections, run_seeds
    from mwcnp_jax.stage_state import load_finished_checkpoints

    if backend is not None:
        config = {**config, "env": {**config["env"], "backend": backend}}
    sections = config_sections(config)
    env, norml, cnp_cfg = sections["env"], sections["norml"], sections["cnp"]
    n_chunks = {
        "meta.ckpt": norml.n_iterations // config["meta_chunk_iterations"],
        "cnp.ckpt": cnp_cfg.n_steps // cnp_cfg.steps_per_chunk,
    }
    meta_params, model, _, _ = load_finished_checkpoints(
        path, env, norml, cnp_cfg, run_seeds(config), n_chunks
    )
    return Run(
        env, config, norml, meta_params, CNP(env.obs_dim, env.act_dim, cnp_cfg), model, model.normalizer
    )


def report(args: argparse.Namespace, command: str) -> Path:
    from mwcnp_jax.adapt import EvalConfig
    from mwcnp_jax.io import read_json
    from mwcnp_jax.results.migrate import upgrade_config
    from mwcnp_jax.world_model import K_STEPS

    config = upgrade_config(read_json(args.run / "config.json", "run config"))
    with default_prng(config["prng_impl"]):
        run = open_run(args.run, config, args.backend)
        horizon = run.env.horizon
        ks = tuple(sorted({min(k, horizon) for k in K_STEPS}))
        base_noise = float(config["eval"].get("imagination_noise", EvalConfig.imagination_noise))
        noises = tuple(args.noises) if args.noises else tuple(dict.fromkeys((base_noise, 0.5, 0.25, 0.0)))
        context = args.context if args.context is not None else default_context(run.env.name)
        start = time.perf_counter()
        measures, ids = measure(run, args, ks, noises, context)
        record = summarise(measures, run, ids, ks, noises, context, args)
    record["command"] = command
    record["seconds"] = time.perf_counter() - start
    record["machine"] = machine()
    out = args.out or args.run / "world_model"
    write_report(record, out)
    return out


@entry_point
def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    from mwcnp_jax.io import FileFormatError
    from mwcnp_jax.run_folder import RunFolderError

    if not (args.run / "config.json").is_file():
        fail(f"{args.run} is not a run folder (no config.json)")
    try:
        out = report(args, " ".join(["python -m experiments.world_model", shlex.join(argv)]))
    except (FileFormatError, RunFolderError, ValueError, KeyError) as err:
        fail(str(err))
    except OSError as err:
        fail(f"{err.strerror or err}: {getattr(err, 'filename', '') or ''}".rstrip(": "))
    except KeyboardInterrupt:
        fail("interrupted", status=130)
    close_progress_bars()
    print((out / "world_model.md").read_text())
    print(f"Report and figures in {out.resolve()}")


if __name__ == "__main__":
    main()
