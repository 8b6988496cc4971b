"""How well the CNP world model predicts real rollouts, one step and many steps ahead.

Pure functions, unbatched (one conditioned model, one real rollout ``[T]``); callers ``vmap``
over rollouts, tasks and seeds. Errors are in units of the dataset's observation scale
(``Normalizer.obs_std``), so ``1.0`` is an error as large as the spread of the observation over
the whole offline dataset. Observation components that never changed in the dataset
(:meth:`CNP._change_scale` is 0 there; the CNP predicts them unchanged) are left out of every
metric: their predicted scale is 0.

* :func:`open_loop_errors`: from each start ``t`` of a real rollout the model is stepped ``k``
  times on its own predictions with the rollout's real actions; the squared normalised error
  against the real observation ``k`` steps later.
* :func:`one_step_scores`: teacher-forced one-step Gaussian NLL (standardised units, the training
  loss) and ``z = (s' - mean) / std`` per component, whence the interval coverages.
* :func:`episode_lengths`: the lengths of episodes ``[..., T]`` (the first episode of each row).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mwcnp_jax.adapt import as_context, first_transitions
from mwcnp_jax.cnp import CNP, STD_FLOOR, CNPModel, clip_to_support
from mwcnp_jax.envs.base import Environment, PyTree
from mwcnp_jax.norml import MetaParams, NormlConfig, make_networks
from mwcnp_jax.rollout import SAMPLERS, Transition, first_episode, imagined_rollout, real_rollout

K_STEPS = (1, 5, 20, 100)
"""The prediction depths of the report (each capped at the horizon)."""
INTERVALS = {"68%": 1.0, "95%": 1.959964}
"""Central intervals of a Gaussian: name -> half-width in standard deviations."""

OBS_GROUPS: dict[str, dict[str, tuple[int, ...]]] = {
    "point": {"position": (0, 1)},
    "cartpole": {"cart": (0, 1), "pole": (2, 3)},
    "walker": {
        "torso height": (0,),
        "torso angle": (1,),
        "joint angles": (2, 3, 4, 5, 6, 7),
        "velocities": tuple(range(8, 17)),
    },
}
"""The observation groups the report averages over, per environment name."""


def obs_groups(env_name: str, obs_dim: int) -> dict[str, tuple[int, ...]]:
    """The observation groups of environment ``env_name`` (every component one group if unknown)."""
    return OBS_GROUPS.get(env_name, {f"obs[{i}]": (i,) for i in range(obs_dim)})


def varying(model: CNPModel) -> jax.Array:
    """``[obs_dim]`` bool: the observation components whose change varied in the dataset."""
    return model.normalizer.delta_std > STD_FLOOR


def open_loop_predictions(
    cnp: CNP,
    model: CNPModel,
    latent: jax.Array,
    rollout: Transition,
    starts: jax.Array,
    k_max: int,
    key: jax.Array,
    noise_scale: float | jax.Array = 0.0,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The model stepped ``k_max`` times from the real observation at each of ``starts [S]``
    (int) of ``rollout [T]``, with the rollout's actions
    -> ``(predicted [S, k_max, obs_dim], real [S, k_max, obs_dim], valid [S, k_max])``.

    ``predicted[i, j]`` is the prediction of ``rollout.next_obs[starts[i] + j]``; ``valid`` is
    ``rollout.mask`` there (False past the rollout's end). ``noise_scale`` 0 follows the
    predicted mean; 1 samples the predicted Gaussian (:meth:`CNP.sample_transition`). A
    non-finite prediction keeps the previous one.
    """
    horizon = rollout.mask.shape[-1]

    def from_start(start, start_key):
        def step(obs, j):
            index = jnp.minimum(start + j, horizon - 1)
            step_key = jax.random.fold_in(start_key, j)
            next_obs, _ = cnp.sample_transition(
                model, latent, step_key, obs, rollout.action[index], noise_scale
            )
            next_obs = jnp.where(jnp.all(jnp.isfinite(next_obs)), next_obs, obs)
            valid = (start + j < horizon) & rollout.mask[index]
            return next_obs, (next_obs, rollout.next_obs[index], valid)

        _, outputs = jax.lax.scan(step, rollout.obs[start], jnp.arange(k_max))
        return outputs

    keys = jax.random.split(key, starts.shape[0])
    return jax.vmap(from_start)(starts, keys)


def open_loop_errors(
    cnp: CNP,
    model: CNPModel,
    latent: jax.Array,
    rollout: Transition,
    starts: jax.Array,
    ks: tuple[int, ...],
    key: jax.Array,
    noise_scale: float | jax.Array = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """Normalised ``k``-step errors for each ``k`` of ``ks`` (each at most the horizon)
    -> ``(error [S, len(ks), obs_dim], valid [S, len(ks)])``.

    ``error = (predicted - real) / obs_std``, 0 where not ``valid`` and on the components that
    never varied (:func:`varying`); see :func:`open_loop_predictions`.
    """
    predicted, real, valid = open_loop_predictions(
        cnp, model, latent, rollout, starts, max(ks), key, noise_scale
    )
    at = jnp.asarray(ks) - 1
    valid = valid[:, at]
    error = (predicted[:, at] - real[:, at]) / model.normalizer.obs_std
    return jnp.where(varying(model) & valid[..., None], error, 0.0), valid


def one_step_scores(
    cnp: CNP, model: CNPModel, latent: jax.Array, rollout: Transition
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Teacher-forced one-step scores along ``rollout [T]``
    -> ``(nll [T, obs_dim], z [T, obs_dim], valid [T])``.

    ``nll``: the Gaussian NLL of the standardised change (the CNP's training loss, per
    component); ``z``: ``(next_obs - mean) / std``; both 0 on the components that never varied.
    ``valid`` is ``rollout.mask``.
    """
    mu, sigma, _ = cnp._standardised_prediction(model, latent, rollout.obs, rollout.action)
    delta = cnp._standardised_delta(model.normalizer, rollout.obs, rollout.next_obs)
    keep = varying(model)
    z = jnp.where(keep, (delta - mu) / sigma, 0.0)
    nll = jnp.where(keep, 0.5 * z**2 + jnp.log(sigma) + 0.5 * math.log(2 * math.pi), 0.0)
    return nll, z, rollout.mask


def episode_lengths(rollouts: Transition) -> jax.Array:
    """The number of counted steps of each row of ``rollouts [..., T]`` -> ``[...]`` int32 (the
    rows being single episodes, as :func:`mwcnp_jax.rollout.real_rollout` makes them)."""
    return jnp.sum(rollouts.mask, axis=-1, dtype=jnp.int32)


# ---- host-side summaries (numpy) ---------------------------------------------------------------


def group_errors(error: np.ndarray, valid: np.ndarray, groups: dict[str, tuple[int, ...]]) -> dict:
    """Per group, from ``error [..., K, obs_dim]`` (:func:`open_loop_errors`) and ``valid [..., K]``:
    the root mean square over the valid samples and the group's components, and the median
    over the valid samples of each sample's RMS over the components (robust to the few
    predictions that run away) -> ``{group: {"rms": [K], "median": [K]}}`` (float64; nan where
    no sample is valid)."""
    error = np.asarray(error, np.float64)
    flat_error = error.reshape(-1, *error.shape[-2:])
    flat_valid = np.asarray(valid, bool).reshape(-1, error.shape[-2])
    counts = flat_valid.sum(0)
    result = {}
    for name, dims in groups.items():
        with np.errstate(over="ignore", invalid="ignore"):
            per_sample = (flat_error[..., list(dims)] ** 2).mean(-1)  # [N, K]
            total = np.where(flat_valid, per_sample, 0.0).sum(0)
            rms = np.sqrt(np.where(counts > 0, total / np.maximum(counts, 1), np.nan))
        median = [
            float(np.median(np.sqrt(per_sample[flat_valid[:, k], k]))) if counts[k] else float("nan")
            for k in range(len(counts))
        ]
        result[name] = {"rms": rms, "median": np.asarray(median)}
    return result


def coverage(z: np.ndarray, valid: np.ndarray, keep: np.ndarray, dims: tuple[int, ...] | None = None) -> dict:
    """Share of the valid entries of ``z [..., T, obs_dim]`` (``valid [..., T]``, components
    ``keep [obs_dim]`` among ``dims``) inside each interval of :data:`INTERVALS` -> ``{name: float}``."""
    z = np.abs(np.asarray(z))
    mask = np.asarray(valid, bool)[..., None] & np.asarray(keep, bool)
    if dims is not None:
        in_dims = np.zeros(z.shape[-1], bool)
        in_dims[list(dims)] = True
        mask = mask & in_dims
    n = mask.sum()
    return {
        name: float(((z <= half) & mask).sum() / n) if n else float("nan") for name, half in INTERVALS.items()
    }


def fitted_noise_scale(z: np.ndarray, valid: np.ndarray, keep: np.ndarray, interval: str = "95%") -> float:
    """The scale of the predicted std whose ``interval`` covers its nominal share of the valid
    ``|z|`` (``z [..., T, obs_dim]``): ``quantile(|z|, p) / half_width``; 1 for a calibrated model."""
    mask = np.asarray(valid, bool)[..., None] & np.asarray(keep, bool)
    values = np.abs(np.asarray(z))[mask]
    nominal = {"68%": 0.682689, "95%": 0.95}[interval]
    return float(np.quantile(values, nominal) / INTERVALS[interval]) if values.size else float("nan")


class TaskMeasures(NamedTuple):
    """The world-model measures of one (seed, task); batched ones carry leading axes.

    ``error [2, R, S, K, obs_dim]`` and ``valid [R, S, K]``: :func:`open_loop_errors` along
    each of ``R`` fresh real rollouts, following the model's mean (index 0) and sampling it at
    the first imagination noise (index 1); ``nll, z [R, T, obs_dim]`` and ``step_valid [R, T]``:
    :func:`one_step_scores`; ``real_length [R]``: the fresh real episodes' lengths;
    ``imagined_length [N, R]``: imagined episodes' lengths at each of ``N`` imagination noises.
    """

    error: jax.Array
    valid: jax.Array
    nll: jax.Array
    z: jax.Array
    step_valid: jax.Array
    real_length: jax.Array
    imagined_length: jax.Array


def measure_task(
    env: Environment,
    norml_cfg: NormlConfig,
    cnp: CNP,
    meta_params: MetaParams,
    model: CNPModel,
    task_params: PyTree,
    key: jax.Array,
    n_rollouts: int,
    starts: jax.Array,
    ks: tuple[int, ...],
    noises: jax.Array,
    n_context: int | None = None,
    clip: float | jax.Array = 0.0,
) -> TaskMeasures:
    """The measures of :class:`TaskMeasures` in one task for one trained seed.

    The CNP is conditioned as the evaluation conditions it (:class:`mwcnp_jax.adapt.Evaluator`):
    on the first episode of one real rollout of the meta-policy sampled as in meta-training
    (``norml_cfg.sampler``), cut to its first ``n_context`` transitions. Then ``n_rollouts``
    fresh real episodes of the same policy are predicted, and as many episodes imagined from
    the conditioning rollout's initial observation at each imagination noise of ``noises [N]``,
    their observations clipped with :func:`clip_to_support` (``clip`` 0: not clipped).
    """
    act = make_networks(env, norml_cfg).act_fn(meta_params.policy)
    context_key, real_key, error_key, imagine_key = jax.random.split(key, 4)
    context = SAMPLERS[norml_cfg.sampler](env, task_params, act, context_key)
    context = first_transitions(first_episode(context), n_context)
    latent = cnp.latent(model, as_context(context))
    real = jax.vmap(lambda k: real_rollout(env, task_params, act, k))(jax.random.split(real_key, n_rollouts))

    def errors(rollout, k):
        return jax.vmap(lambda noise: open_loop_errors(cnp, model, latent, rollout, starts, ks, k, noise))(
            jnp.stack([jnp.zeros_like(noises[0]), noises[0]])
        )

    error, valid = jax.vmap(errors)(real, jax.random.split(error_key, n_rollouts))
    nll, z, step_valid = jax.vmap(lambda r: one_step_scores(cnp, model, latent, r))(real)

    def imagined_lengths(noise):
        def sample(k, obs, action):
            next_obs, done = cnp.sample_transition(model, latent, k, obs, action, noise)
            return clip_to_support(model, next_obs, clip), done

        keys = jax.random.split(imagine_key, n_rollouts)
        rollouts = jax.vmap(lambda k: imagined_rollout(env, sample, act, k, context.obs[0]))(keys)
        return episode_lengths(rollouts)

    return TaskMeasures(
        jnp.moveaxis(error, 1, 0),
        valid[:, 0],
        nll,
        z,
        step_valid,
        episode_lengths(real),
        jax.vmap(imagined_lengths)(noises),
    )
