"""The world-model report: its metrics on a model whose answers are known, and its command."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import world_model as world_model_cli
from mwcnp_jax.cnp import CNPModel, Normalizer, clip_to_support
from mwcnp_jax.envs.point import OBS_SCALE, point_dynamics
from mwcnp_jax.rollout import real_rollout
from mwcnp_jax.world_model import (
    coverage,
    episode_lengths,
    fitted_noise_scale,
    group_errors,
    one_step_scores,
    open_loop_errors,
)

PHI = 0.7
Z_SHIFT = jnp.array([0.5, 1.5])  # the known one-step z of the fake model, per component


@dataclasses.dataclass(frozen=True)
class TrueDynamicsCNP:
    """A stand-in for :class:`mwcnp_jax.cnp.CNP` that predicts the point agent's true dynamics
    (``bias`` added to every predicted change), with unit predicted std; its one-step
    ``_standardised_prediction`` is off by :data:`Z_SHIFT` standard deviations."""

    bias: float = 0.0

    def _true_next(self, obs, action):
        step = lambda o, a: point_dynamics(o / OBS_SCALE, a, jnp.float32(PHI)) * OBS_SCALE
        return jnp.vectorize(step, signature="(d),(d)->(d)")(obs, action)

    def sample_transition(self, model, latent, key, obs, action, noise_scale=1.0):
        noise = noise_scale * jax.random.normal(key, obs.shape)
        return self._true_next(obs, action) + self.bias + noise, jnp.zeros((), bool)

    def _standardised_delta(self, norm, obs, next_obs):
        return (next_obs - obs - norm.delta_mean) / norm.delta_std

    def _standardised_prediction(self, model, latent, obs, action):
        delta = self._standardised_delta(model.normalizer, obs, self._true_next(obs, action))
        sigma = jnp.ones_like(delta)
        return delta - Z_SHIFT * sigma, sigma, jnp.zeros(obs.shape[:-1])


@pytest.fixture(scope="module")
def rollout(point_env):
    act = lambda key, obs: 0.05 * jax.random.normal(key, (2,))  # far from the walls: no clipping
    params = point_env.task_params(jnp.asarray(0)).replace(phi=jnp.float32(PHI))
    return real_rollout(point_env, params, act, jax.random.PRNGKey(3))


@pytest.fixture(scope="module")
def model():
    return CNPModel({}, Normalizer.identity(2, 2))


def test_a_perfect_model_has_no_open_loop_error_and_a_biased_one_a_growing_one(rollout, model):
    starts, ks, key = jnp.arange(10), (1, 5, 10), jax.random.PRNGKey(0)
    error, valid = open_loop_errors(TrueDynamicsCNP(), model, None, rollout, starts, ks, key)
    assert error.shape == (10, 3, 2) and valid.shape == (10, 3)
    np.testing.assert_allclose(np.asarray(error), 0.0, atol=1e-6)
    # a start at t can be checked k steps later only while t + k <= T = 10
    np.testing.assert_array_equal(np.asarray(valid).sum(0), [10, 6, 1])
    biased, _ = open_loop_errors(TrueDynamicsCNP(bias=0.01), model, None, rollout, starts, ks, key)
    errors = group_errors(np.asarray(biased), np.asarray(valid), {"position": (0, 1)})["position"]
    np.testing.assert_allclose(errors["rms"], [0.01 * k for k in ks], rtol=1e-3)  # the bias adds up
    np.testing.assert_allclose(errors["median"], [0.01 * k for k in ks], rtol=1e-3)
    sampled, _ = open_loop_errors(TrueDynamicsCNP(), model, None, rollout, starts, ks, key, 1.0)
    assert float(jnp.mean(sampled[:, 0] ** 2)) > 0.1  # a sampled step is off by the unit noise


def test_one_step_coverage_and_nll_of_a_model_off_by_known_z(rollout, model):
    nll, z, valid = one_step_scores(TrueDynamicsCNP(), model, None, rollout)
    np.testing.assert_allclose(np.asarray(z), np.broadcast_to(Z_SHIFT, (10, 2)), rtol=1e-5)
    expected_nll = np.broadcast_to(0.5 * Z_SHIFT**2 + 0.5 * np.log(2 * np.pi), (10, 2))
    np.testing.assert_allclose(np.asarray(nll), expected_nll, rtol=1e-5)
    keep = np.ones(2, bool)
    z, valid = np.asarray(z), np.asarray(valid)
    assert coverage(z, valid, keep) == {"68%": 0.5, "95%": 1.0}  # |z| 0.5 inside both, 1.5 the 95% only
    assert coverage(z, valid, keep, dims=(1,)) == {"68%": 0.0, "95%": 1.0}
    assert coverage(z, valid, np.array([True, False])) == {"68%": 1.0, "95%": 1.0}  # a left-out component
    # the 95% quantile of |z| in {0.5, 1.5} is 1.5: the std would have to shrink to 1.5 / 1.96
    assert fitted_noise_scale(z, valid, keep) == pytest.approx(1.5 / 1.959964, rel=1e-4)


def test_episode_lengths_and_clipping_to_the_data(rollout, model):
    assert int(episode_lengths(rollout)) == 10
    assert int(episode_lengths(rollout._replace(mask=jnp.arange(10) < 4))) == 4
    obs = jnp.array([[3.0, -0.5], [-4.0, 0.2]])
    np.testing.assert_allclose(np.asarray(clip_to_support(model, obs, 2.0)), [[2.0, -0.5], [-2.0, 0.2]])
    np.testing.assert_array_equal(np.asarray(clip_to_support(model, obs, 0.0)), np.asarray(obs))


def test_the_command_writes_the_report_of_a_finished_run(point_run, tmp_path, capsys):
    out = tmp_path / "wm"
    world_model_cli.main(
        [str(point_run), "--tasks", "2", "--rollouts", "2", "--noises", "1", "0", "--out", str(out)]
    )
    printed = capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == sorted(world_model_cli.FILES)
    record = json.loads((out / "world_model.json").read_text())
    assert record["ks"] == [1, 5, 10]  # 20 and 100 capped at the point agent's horizon 10
    assert record["open_loop_samples"] == [
        2 * 2 * 2 * 10,
        2 * 2 * 2 * 6,
        2 * 2 * 2 * 1,
    ]  # seeds x tasks x rollouts x starts
    assert all(0 <= c <= 1 for group in record["coverage"].values() for c in group.values())
    assert record["held_out_coverage_at_fitted_scale"]["scale"] > 0  # fitted on task 0, tested on 1
    assert record["episode_length"]["real"]["mean"] == 10  # no early end in the point task
    assert set(record["episode_length"]["imagined"]) == {"1", "0"}
    assert "| position |" in printed and printed.strip().endswith(str(out.resolve()))


@pytest.mark.parametrize(
    ("argv", "code", "message"),
    [
        (["/nonexistent/run"], 1, "error: /nonexistent/run is not a run folder (no config.json)"),
        (["somewhere", "--rollouts", "0"], 2, "--rollouts must be positive, got 0"),
    ],
)
def test_bad_input_ends_with_one_line(argv, code, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        world_model_cli.main(argv)
    assert exit_.value.code == code
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(message)


def test_the_evaluation_clips_imagined_observations_only_when_asked():
    from mwcnp_jax.adapt import EvalConfig

    assert EvalConfig().imagination_clip == 0.0  # the paper's imagination: not clipped
    with pytest.raises(ValueError, match="imagination_clip"):
        EvalConfig(imagination_clip=-1.0)
