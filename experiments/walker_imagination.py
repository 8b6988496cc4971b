"""Why imagined Walker episodes end: the termination causes of real and imagined rollouts of a
finished Walker run's meta-policy, and the calibration of its CNP's one-step predictions.

    python -m experiments.walker_imagination RUN [--tasks 10] [--rollouts 8] [--noise 1] [-- FLAGS]

The run is reopened with its own ``config.json``; ``FLAGS`` (``python -m experiments.walker``
flags) may change ``eval.*`` fields on top of it. For each of the first ``--tasks`` target tasks,
the evaluation's adaptation rollouts (``Evaluator.adaptation_rollouts``): ``--rollouts`` real
rollouts of the meta-policy, the first conditioning the CNP, and one fewer imagined from its
initial observation with imagination noise ``--noise``. Prints
the mean episode lengths, how many episodes ended by each cause (height below or above its
range, torso angle out of range, the CNP's termination head, the horizon) and, teacher-forced
along the first real rollouts, the mean ``|z|`` of the CNP's one-step predictions per observation
dimension (0.80 for a calibrated Gaussian) and how often the head fires.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli import entry_point, fail, run_config, run_main, split_tool_argv
from experiments.walker import PRESETS
from mwcnp_jax.adapt import Evaluator
from mwcnp_jax.cnp import CNP
from mwcnp_jax.envs.walker import ANGLE_RANGE, HEIGHT_RANGE
from mwcnp_jax.pipeline import load_trained
from mwcnp_jax.rollout import Transition

CAUSES = ("height below range", "height above range", "angle out of range", "termination head", "horizon")


def end_causes(rollouts: Transition) -> Counter:
    """Why the rollouts ``[..., T]`` ended: a count per entry of :data:`CAUSES`."""
    done = np.asarray(rollouts.done & rollouts.mask).reshape(-1, rollouts.done.shape[-1])
    next_obs = np.asarray(rollouts.next_obs).reshape(*done.shape, -1)
    last = next_obs[np.arange(len(done)), np.argmax(done, axis=1)]  # the step that ended it
    height, angle = last[:, 0], last[:, 1]
    conditions = {  # checked in this order; none of them: the termination head
        "horizon": ~done.any(1),
        "height below range": height <= HEIGHT_RANGE[0],
        "height above range": height >= HEIGHT_RANGE[1],
        "angle out of range": (angle <= ANGLE_RANGE[0]) | (angle >= ANGLE_RANGE[1]),
    }
    cause = np.select(
        list(conditions.values()),
        [CAUSES.index(c) for c in conditions],
        default=CAUSES.index("termination head"),
    )
    return Counter({name: int(np.sum(cause == i)) for i, name in enumerate(CAUSES)})


def diagnose(cfg, run: Path, n_tasks: int, n_rollouts: int, noise: float) -> dict:
    """-> ``real [tasks, n_rollouts, T]`` and ``imagined [tasks, n_rollouts - 1, T]`` rollouts (as
    the evaluation makes them), ``z [tasks, T, obs_dim]`` and the head's probability
    ``p_head [tasks, T]`` teacher-forced along each task's first real rollout."""
    env = cfg.env
    meta_params, cnp_model, _, _ = load_trained(run, cfg, tuple(range(cfg.seed, cfg.seed + cfg.seeds)))
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # the run's first seed
    meta_params, cnp_model = first(meta_params), first(cnp_model)
    cnp = CNP(env.obs_dim, env.act_dim, cfg.cnp)
    eval_cfg = dataclasses.replace(cfg.eval, n_adaptation_rollouts=n_rollouts, imagination_noise=noise)
    evaluator = Evaluator(env, cfg.norml, cnp, eval_cfg)

    def one_task(params, key):
        real, _, imagined, latent = evaluator.adaptation_rollouts(meta_params, cnp_model, params, key)
        mean, std = cnp.predict(cnp_model, latent, real.obs[0], real.action[0])
        p_head = cnp.termination_prob(cnp_model, latent, real.obs[0], real.action[0])
        return real, imagined, (mean - real.next_obs[0]) / std, p_head

    targets = env.task_params(jnp.asarray(env.target_task_ids[:n_tasks]))
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), n_tasks)
    real, imagined, z, p_head = jax.device_get(jax.jit(jax.vmap(one_task))(targets, keys))
    return {"real": real, "imagined": imagined, "z": z, "p_head": p_head}


def report_lines(result: dict) -> list[str]:
    real, imagined = result["real"], result["imagined"]
    first_mask = real.mask[:, 0]
    lines = [
        f"episode length: real {real.mask.sum(-1).mean():.1f}, imagined {imagined.mask.sum(-1).mean():.1f}"
    ]
    for name, rollouts in (("real", real), ("imagined", imagined)):
        causes = end_causes(rollouts)
        lines.append(f"{name} episodes ended by: " + ", ".join(f"{c} {causes[c]}" for c in CAUSES))
    z = np.abs(result["z"])[first_mask].mean(0)
    p_head = result["p_head"][first_mask]
    real_ends = (real.done & real.mask)[:, 0]
    lines += [
        f"one-step mean |z| per observation dimension: {np.array2string(z, precision=2)}",
        f"termination head above 0.5 on {100 * np.mean(p_head > 0.5):.1f}% of real steps "
        f"(real episode ends: {100 * real_ends.sum() / first_mask.sum():.1f}% of steps)",
    ]
    return lines


@entry_point
def main(argv: Sequence[str] | None = None) -> None:
    own, walker_flags = split_tool_argv(argv)
    parser = argparse.ArgumentParser(
        prog="python -m experiments.walker_imagination", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("run", type=Path, help="a finished Walker run folder")
    parser.add_argument("--tasks", type=int, default=10)
    parser.add_argument("--rollouts", type=int, default=9, help="real rollouts per task (>= 2)")
    parser.add_argument("--noise", type=float, default=1.0, help="imagination noise scale")
    args = parser.parse_args(own)
    if args.tasks <= 0 or args.rollouts < 2 or args.noise < 0:
        parser.error("--tasks must be positive, --rollouts at least 2 and --noise non-negative")
    cfg = run_config(PRESETS, args.run, walker_flags, prog="python -m experiments.walker")
    if cfg.env.name != "walker":
        fail(f"{args.run} is a {cfg.env.name} run; walker_imagination reads Walker runs only")
    cfg = dataclasses.replace(cfg, out=args.run / "imagination_diagnostics")  # never written
    run_main(
        cfg,
        lambda: print(
            "\n".join(
                report_lines(
                    diagnose(
                        cfg, args.run, min(args.tasks, cfg.env.num_target_tasks), args.rollouts, args.noise
                    )
                )
            )
        ),
    )


if __name__ == "__main__":
    main()
