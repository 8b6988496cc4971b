"""Why imagined Walker episodes end: the termination causes of real and imagined rollouts of a
finished Walker run's meta-policy, and the calibration of its CNP's one-step predictions.

    python -m experiments.walker_imagination RUN [--tasks 10] [--rollouts 8] [--noise 1] [-- FLAGS]

``FLAGS`` are the ``python -m experiments.walker`` flags the run was made with (none for the
default run); the run's config must match them. For each of the first ``--tasks`` target tasks,
``--rollouts`` real rollouts of the meta-policy; the first conditions the CNP, and as many
rollouts are imagined from its initial observation with imagination noise ``--noise``. Prints
the mean episode lengths, how many episodes ended by each cause (height below or above its
range, torso angle out of range, the CNP's termination head, the horizon) and, teacher-forced
along the first real rollouts, the mean ``|z|`` of the CNP's one-step predictions per observation
dimension (0.80 for a calibrated Gaussian) and how often the head fires.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections import Counter
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from experiments.cli import parse_config, run_main
from experiments.walker import PRESETS
from mwcnp_jax.adapt import as_context
from mwcnp_jax.cnp import CNP
from mwcnp_jax.envs.walker import ANGLE_RANGE, HEIGHT_RANGE
from mwcnp_jax.norml import make_networks
from mwcnp_jax.pipeline import load_trained
from mwcnp_jax.rollout import Transition, imagined_rollout, real_rollout

CAUSES = ("height below range", "height above range", "angle out of range", "termination head", "horizon")


def end_cause(next_obs: np.ndarray, done: np.ndarray) -> str:
    """Why one rollout ended: ``next_obs [T, obs_dim]``, ``done [T]`` (masked)."""
    if not done.any():
        return "horizon"
    height, angle = next_obs[np.argmax(done), :2]
    if height <= HEIGHT_RANGE[0]:
        return "height below range"
    if height >= HEIGHT_RANGE[1]:
        return "height above range"
    if not ANGLE_RANGE[0] < angle < ANGLE_RANGE[1]:
        return "angle out of range"
    return "termination head"


def end_causes(rollouts: Transition) -> Counter:
    """Causes over rollouts with leading axes ``[..., T]``."""
    next_obs = np.asarray(rollouts.next_obs).reshape(-1, *rollouts.next_obs.shape[-2:])
    done = np.asarray(rollouts.done & rollouts.mask).reshape(-1, rollouts.done.shape[-1])
    return Counter(end_cause(o, d) for o, d in zip(next_obs, done))


def diagnose(cfg, run: Path, n_tasks: int, n_rollouts: int, noise: float) -> dict:
    """-> ``{real, imagined}`` rollouts ``[tasks, rollouts, T]``, ``z [tasks, T, obs_dim]`` and the
    head's probability ``p_head [tasks, T]`` on the first real rollouts."""
    env = cfg.env
    meta_params, cnp_model, _ = load_trained(run, cfg, tuple(range(cfg.seed, cfg.seed + cfg.seeds)))
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # the run's first seed
    meta_params, cnp_model = first(meta_params), first(cnp_model)
    cnp = CNP(env.obs_dim, env.act_dim, cfg.cnp)
    act = make_networks(env, cfg.norml).act_fn(meta_params.policy)

    def one_task(params, key):
        real_key, imagine_key = jax.random.split(key)
        real = jax.vmap(lambda k: real_rollout(env, params, act, k))(jax.random.split(real_key, n_rollouts))
        context = jax.tree_util.tree_map(lambda x: x[:1], real)
        latent = cnp.latent(cnp_model, as_context(context))
        sample = lambda k, obs, action: cnp.sample_transition(cnp_model, latent, k, obs, action, noise)
        imagined = jax.vmap(lambda k: imagined_rollout(env, sample, act, k, real.obs[0, 0]))(
            jax.random.split(imagine_key, n_rollouts))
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
    lines = [f"episode length: real {real.mask.sum(-1).mean():.1f}, imagined {imagined.mask.sum(-1).mean():.1f}"]
    for name, rollouts in (("real", real), ("imagined", imagined)):
        causes = end_causes(rollouts)
        lines.append(f"{name} episodes ended by: " + ", ".join(f"{c} {causes[c]}" for c in CAUSES))
    z = np.abs(result["z"])[first_mask].mean(0)
    p_head = result["p_head"][first_mask]
    real_ends = (real.done & real.mask)[:, 0]
    lines += [f"one-step mean |z| per observation dimension: {np.array2string(z, precision=2)}",
              f"termination head above 0.5 on {100 * np.mean(p_head > 0.5):.1f}% of real steps "
              f"(real episode ends: {100 * real_ends.sum() / first_mask.sum():.1f}% of steps)"]
    return lines


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    own, walker_flags = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    parser = argparse.ArgumentParser(prog="python -m experiments.walker_imagination",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a finished Walker run folder")
    parser.add_argument("--tasks", type=int, default=10)
    parser.add_argument("--rollouts", type=int, default=8)
    parser.add_argument("--noise", type=float, default=1.0, help="imagination noise scale")
    args = parser.parse_args(own)
    if args.tasks <= 0 or args.rollouts <= 0 or args.noise < 0:
        parser.error("--tasks and --rollouts must be positive and --noise non-negative")
    cfg = parse_config(PRESETS, walker_flags, prog="python -m experiments.walker")
    cfg = dataclasses.replace(cfg, out=args.run / "imagination_diagnostics")  # never written
    run_main(cfg, lambda: print("\n".join(report_lines(
        diagnose(cfg, args.run, min(args.tasks, cfg.env.num_target_tasks), args.rollouts, args.noise)))))


if __name__ == "__main__":
    main()
