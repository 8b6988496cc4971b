"""The Walker on video: ``python -m experiments.render RUN [--task 0] [--out DIR] [-- FLAGS]``.

For one target task of a finished Walker run, writes an animated GIF (and a PNG still) of three
rollouts side by side: the meta-policy's real rollout (the data MWCNP adapts from), the MWCNP-
adapted policy's real rollout, and a rollout imagined in the CNP from the same initial
observation. All three are drawn from observations alone: the joint positions are the observed
(or, imagined, predicted) ``qpos[1:]`` and the x position is integrated from the observed
(predicted) forward velocity ``obs[8]``, so the panels compare like with like. A rollout that has
ended stays on its last frame. The run is reopened with its own ``config.json``; ``FLAGS``
(``python -m experiments.walker`` flags) may change ``eval.*`` fields on top of it.

Rendering is offscreen with MuJoCo's renderer; ``MUJOCO_GL`` picks the OpenGL backend (default
here ``egl``; ``osmesa`` is the software alternative).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; read when mujoco is first imported

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np

PANELS = ("real rollout (meta-policy)", "adapted policy (MWCNP), real", "imagined in the CNP")


def observed_qpos(obs: np.ndarray, next_obs: np.ndarray, mask: np.ndarray, dt: float) -> np.ndarray:
    """Walker positions along one rollout from its observations ``[T, 17]`` and ``mask [T]``
    -> ``qpos [L + 1, 9]`` (``L`` steps taken): ``qpos[1:] = obs[:8]``, and ``x`` starts at 0 and
    advances by ``dt`` times the forward velocity ``obs[8]`` observed at the end of each step."""
    steps = int(np.sum(mask))
    observations = np.concatenate([obs[:1], next_obs[:steps]])
    x = np.concatenate([[0.0], np.cumsum(dt * next_obs[:steps, 8])])
    return np.concatenate([x[:, None], observations[:, :8]], axis=1)


class Renderer:
    """Offscreen frames of the Walker at given positions, seen from the side by a still camera."""

    def __init__(self, size: int):
        import mujoco

        from mwcnp_jax.envs.walker import XML_PATH

        self._mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_path(XML_PATH)
        self.data = mujoco.MjData(self.model)
        try:
            self.renderer = mujoco.Renderer(self.model, size, size)
        except Exception as err:  # no OpenGL context: name the backend and the way out
            raise RuntimeError(
                f"cannot open an offscreen OpenGL context with MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL')!r} ({err}); try MUJOCO_GL=egl or osmesa"
            ) from err
        self.camera = mujoco.MjvCamera()
        self.camera.distance, self.camera.elevation, self.camera.azimuth = 3.6, -10.0, 90.0

    def frame(self, qpos: np.ndarray, centre_x: float) -> np.ndarray:
        """``qpos [9]``, the camera aimed at ``x = centre_x`` -> an RGB image ``[size, size, 3]`` uint8."""
        self.data.qpos[:] = qpos
        self._mujoco.mj_kinematics(self.model, self.data)
        self.camera.lookat[:] = (centre_x, 0.0, 0.9)
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()

    def close(self) -> None:
        self.renderer.close()


def compose(panels: Sequence[np.ndarray], titles: Sequence[str], captions: Sequence[str]):
    """Images side by side, each with a title above and a caption below -> a PIL image."""
    from PIL import Image, ImageDraw

    size = panels[0].shape[0]
    strip = 14
    canvas = Image.new("RGB", (size * len(panels), size + 2 * strip), "white")
    draw = ImageDraw.Draw(canvas)
    for i, (panel, title, caption) in enumerate(zip(panels, titles, captions, strict=True)):
        canvas.paste(Image.fromarray(panel), (i * size, strip))
        draw.text((i * size + 4, 1), title, fill="black")
        draw.text((i * size + 4, size + strip + 1), caption, fill="black")
    return canvas


def animation_frames(renderer: Renderer, trajectories: Sequence[np.ndarray], every: int, max_frames: int):
    """Composed frames of ``trajectories [L_i + 1, 9]`` played together, one every ``every`` steps;
    each stays on its last position once it has ended. Each panel's camera stays still, aimed at
    the middle of its walker's path, so the floor shows how far it walked (and the GIF stays small)."""
    longest = max(len(q) for q in trajectories)
    centres = [0.5 * (q[:, 0].min() + q[:, 0].max()) for q in trajectories]
    steps = list(range(0, longest, every))[:max_frames]
    frames = []
    for t in steps:
        panels, captions = [], []
        for qpos, centre in zip(trajectories, centres, strict=True):
            last = len(qpos) - 1
            panels.append(renderer.frame(qpos[min(t, last)], centre))
            captions.append(
                f"step {min(t, last)}"
                + (" (ended)" if t >= last else "")
                + f", x = {qpos[min(t, last), 0]:.2f} m"
            )
        frames.append(compose(panels, PANELS, captions))
    return frames


def save_gif(frames, path: Path, frame_seconds: float) -> None:
    """An animated GIF through Pillow (64 colours, no dithering: a few hundred KiB for a 200-step
    episode), written whole to a temporary file and then moved."""
    from PIL import Image

    frames = [frame.quantize(colors=64, dither=Image.Dither.NONE) for frame in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    frames[0].save(
        partial,
        format="GIF",
        save_all=True,
        append_images=frames[1:],
        loop=0,
        duration=int(1000 * frame_seconds),
        optimize=True,
    )
    os.replace(partial, path)


def walker_rollouts(cfg, run: Path, task: int, seed: int, noise: float):
    """The three rollouts of target task number ``task`` -> ``[real, adapted, imagined]`` Transitions
    ``[T]`` (host arrays) and the task's id."""
    import jax

    from mwcnp_jax.adapt import Evaluator
    from mwcnp_jax.cnp import CNP
    from mwcnp_jax.pipeline import load_trained

    env = cfg.env
    meta_params, cnp_model, _, _ = load_trained(run, cfg, tuple(range(cfg.seed, cfg.seed + cfg.seeds)))
    first = lambda tree: jax.tree_util.tree_map(lambda x: x[0], tree)  # the run's first training seed
    meta_params, cnp_model = first(meta_params), first(cnp_model)
    eval_cfg = dataclasses.replace(cfg.eval, n_eval_rollouts=1, n_kept_imagined=1, imagination_noise=noise)
    evaluator = Evaluator(env, cfg.norml, CNP(env.obs_dim, env.act_dim, cfg.cnp), eval_cfg)
    task_id = env.target_task_ids[task]
    params = first(env.task_params(jax.numpy.asarray([task_id])))
    result = jax.jit(evaluator.evaluate_task)(meta_params, cnp_model, params, jax.random.PRNGKey(seed))
    result = jax.device_get(result)
    imagined = jax.tree_util.tree_map(lambda x: x[0], result.imagined)
    return [result.real, result.evaluated["MWCNP"], imagined], task_id


def render(
    cfg, run: Path, out: Path, task: int, seed: int, noise: float, size: int, every: int, max_frames: int
) -> tuple[Path, Path]:
    """Write ``out/walker_task_<id>.gif`` and its middle frame as ``.png`` -> the two paths."""
    rollouts, task_id = walker_rollouts(cfg, run, task, seed, noise)
    dt = cfg.env.dt
    trajectories = [
        observed_qpos(np.asarray(r.obs), np.asarray(r.next_obs), np.asarray(r.mask), dt) for r in rollouts
    ]
    renderer = Renderer(size)
    try:
        frames = animation_frames(renderer, trajectories, every, max_frames)
    finally:
        renderer.close()
    gif = out / f"walker_task_{task_id}.gif"
    save_gif(frames, gif, every * dt)
    still = gif.with_suffix(".png")
    frames[len(frames) // 2].save(still, format="PNG")
    return gif, still


def main(argv: Sequence[str] | None = None) -> None:
    from experiments.cli import entry_point

    entry_point(_main)(argv)


def _main(argv: Sequence[str] | None) -> None:
    from experiments.cli import fail, run_config, run_main, split_tool_argv
    from experiments.walker import PRESETS

    own, walker_flags = split_tool_argv(argv)
    parser = argparse.ArgumentParser(
        prog="python -m experiments.render", description=__doc__.split("\n\n")[1]
    )
    parser.add_argument("run", type=Path, help="a finished Walker run folder (config.json, checkpoints/)")
    parser.add_argument("--task", type=int, default=0, help="which target task, counted from 0")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default RUN/videos)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the rollouts")
    parser.add_argument(
        "--noise", type=float, default=1.0, help="imagination noise scale (1: the paper's sampling)"
    )
    parser.add_argument("--size", type=int, default=160, help="pixels per panel side")
    parser.add_argument("--every", type=int, default=3, help="draw one frame every N env steps")
    parser.add_argument("--max-frames", type=int, default=1000, help="stop after this many frames")
    args = parser.parse_args(own)
    if args.size < 16 or args.every < 1 or args.max_frames < 1 or args.noise < 0:
        parser.error("--size must be at least 16, --every and --max-frames positive, --noise non-negative")
    cfg = run_config(PRESETS, args.run, walker_flags, prog="python -m experiments.walker")
    if cfg.env.name != "walker":
        fail(f"{args.run} is a {cfg.env.name} run; render draws Walker runs only")
    if not 0 <= args.task < cfg.env.num_target_tasks:
        parser.error(f"--task must be in [0, {cfg.env.num_target_tasks}), got {args.task}")
    cfg = dataclasses.replace(cfg, out=args.run / "videos")  # load_trained refuses out == run
    out = args.out or args.run / "videos"

    def run():
        try:
            gif, still = render(
                cfg, args.run, out, args.task, args.seed, args.noise, args.size, args.every, args.max_frames
            )
        except RuntimeError as err:
            fail(str(err))
        print(f"wrote {gif} ({gif.stat().st_size // 1024} KiB) and {still}")

    run_main(cfg, run)


if __name__ == "__main__":
    main()
