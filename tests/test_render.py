"""The Walker video: positions from observations, and offscreen frames written as a GIF."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from subprocess_env import subprocess_env

from experiments import render
from experiments.render import observed_qpos

ROOT = Path(__file__).parents[1]


def test_positions_come_from_the_observations_and_x_from_the_velocity():
    T, dt = 6, 0.016
    obs = np.random.default_rng(0).normal(size=(T, 17))
    next_obs = np.random.default_rng(1).normal(size=(T, 17))
    mask = np.arange(T) < 4  # the episode ended after 4 steps
    qpos = observed_qpos(obs, next_obs, mask, dt)
    assert qpos.shape == (5, 9)
    np.testing.assert_array_equal(qpos[0, 1:], obs[0, :8])
    np.testing.assert_array_equal(qpos[1:, 1:], next_obs[:4, :8])
    np.testing.assert_allclose(qpos[:, 0], np.concatenate([[0.0], np.cumsum(dt * next_obs[:4, 8])]))


FRAMES_SCRIPT = """
import sys
import numpy as np
from pathlib import Path
from PIL import Image
from experiments.render import PANELS, Renderer, animation_frames, save_gif

try:
    renderer = Renderer(48)
except RuntimeError as err:
    print("NO_GL", err)
    sys.exit(0)
standing = np.array([0.0, 1.25, 0, 0, 0, 0, 0, 0, 0])
walked = standing + np.array([1.0, 0, 0.3, 0, 0, 0, 0, 0, 0])
fallen = standing + np.array([0.0, -0.9, 1.2, 0, 0, 0, 0, 0, 0])
paths = [np.linspace(standing, walked, 5), np.linspace(standing, fallen, 3), standing[None]]
frames = animation_frames(renderer, paths, every=2, max_frames=10)
renderer.close()
out = Path(sys.argv[1])
save_gif(frames, out, 0.05)
gif = Image.open(out)
pixels = [np.asarray(f.convert("RGB"))[14:-14] for f in frames]  # the renders, not the text strips
print("FRAMES", gif.n_frames, gif.size, len(PANELS))
print("MOVED", float(np.abs(pixels[0][:, :48].astype(int) - pixels[-1][:, :48]).mean()))
print("STILL", float(np.abs(pixels[0][:, 96:].astype(int) - pixels[-1][:, 96:]).mean()))
"""


@pytest.mark.slow
def test_offscreen_frames_of_three_rollouts_become_a_gif(tmp_path):
    env = subprocess_env()
    env.setdefault("MUJOCO_GL", "egl")
    result = subprocess.run(
        [sys.executable, "-c", FRAMES_SCRIPT, str(tmp_path / "clip.gif")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    lines = dict(
        line.split(" ", 1)
        for line in result.stdout.strip().splitlines()
        if line.split(" ", 1)[0] in ("NO_GL", "FRAMES", "MOVED", "STILL")
    )
    if "NO_GL" in lines:
        pytest.skip(f"no offscreen OpenGL backend here (MUJOCO_GL={env['MUJOCO_GL']}): {lines['NO_GL']}")
    assert lines["FRAMES"] == "3 (144, 76) 3"  # steps 0, 2, 4 of the longest path; 3 panels of 48 px
    assert float(lines["MOVED"]) > 1.0  # the walking panel changes
    assert float(lines["STILL"]) == 0.0  # the one-position panel does not


def test_render_refuses_a_folder_without_a_finished_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        render.main([str(tmp_path / "none")])
    err = capsys.readouterr().err
    assert stop.value.code == 1
    assert err.strip().splitlines()[-1].startswith("error: ") and "Traceback" not in err
    assert not (tmp_path / "none").exists()
