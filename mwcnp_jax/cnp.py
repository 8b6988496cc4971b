"""MW-CNP: a Conditional Neural Process world model ``p(s' | s, a, r)``.

The encoder maps each context transition ``(s, a, s')`` to ``r_k``; the task latent is their mean;
the decoder maps ``[s_q, a_q] ++ r`` to a diagonal Gaussian over ``s'_q``. Inputs and the
predicted change ``s' - s`` are standardised with dataset statistics (:class:`Normalizer`, fixed
before training, never optimised): the mean is ``s + delta_mean + delta_std * mu_net`` and the
scale ``delta_std * (softplus(sigma_raw) + min_sigma)``. The loss is the Gaussian NLL of the
standardised targets, which differs from the NLL of ``s'`` by a constant.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mwcnp_jax.networks import CNPDecoder, CNPEncoder, gaussian_log_prob


@dataclasses.dataclass(frozen=True)
class CNPConfig:
    """CNP sizes and training settings (defaults: DeepMind's CNP notebook sizes)."""

    encoder_hidden: tuple[int, ...] = (128, 128, 128)
    latent_dim: int = 128
    decoder_hidden: tuple[int, ...] = (128, 128)
    min_sigma: float = 1e-3
    learning_rate: float = 1e-3
    batch_tasks: int = 64
    min_context: int = 1
    max_context: int = 10
    n_targets: int = 32
    n_steps: int = 4000
    steps_per_chunk: int = 500
    validation_fraction: float = 0.05
    validation_batches: int = 8

    def __post_init__(self):
        for name in ("batch_tasks", "min_context", "max_context", "n_targets", "n_steps",
                     "steps_per_chunk", "latent_dim", "validation_batches"):
            if getattr(self, name) <= 0:
                raise ValueError(f"cnp.{name} must be positive, got {getattr(self, name)}")
        if self.min_context > self.max_context:
            raise ValueError(
                f"cnp.min_context={self.min_context} exceeds cnp.max_context={self.max_context}"
            )
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError(f"cnp.validation_fraction must be in (0, 1), got {self.validation_fraction}")


@struct.dataclass
class Normalizer:
    """Standardisation statistics, each ``[dim]``."""

    obs_mean: jax.Array
    obs_std: jax.Array
    action_mean: jax.Array
    action_std: jax.Array
    delta_mean: jax.Array
    delta_std: jax.Array


@struct.dataclass
class CNPModel:
    """A trained world model: network weights and the fixed normaliser."""

    net: dict
    normalizer: Normalizer


@struct.dataclass
class CNPTrainState:
    model: CNPModel
    opt_state: optax.OptState
    step: jax.Array  # [] int32


class ContextBatch(NamedTuple):
    """Transitions with a validity mask; leading axes ``[..., N]``."""

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    mask: jax.Array


class CNPBatch(NamedTuple):
    """A training batch: ``context`` ``[B, max_context]`` and ``target`` ``[B, n_targets]``."""

    context: ContextBatch
    target: ContextBatch


def fit_normalizer(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray,
                   mask: np.ndarray) -> Normalizer:
    """Statistics of the valid transitions; ``obs [..., d]`` with ``mask [...]``."""
    valid = np.asarray(mask, bool)
    stats = lambda x: (x[valid].mean(0), np.maximum(x[valid].std(0), 1e-6))
    obs_mean, obs_std = stats(np.asarray(obs))
    action_mean, action_std = stats(np.asarray(action))
    delta_mean, delta_std = stats(np.asarray(next_obs) - np.asarray(obs))
    as_jnp = lambda x: jnp.asarray(x, jnp.float32)
    return Normalizer(*map(as_jnp, (obs_mean, obs_std, action_mean, action_std, delta_mean, delta_std)))


@dataclasses.dataclass(frozen=True)
class CNP:
    """The MW-CNP functions for one environment's dimensions; all pure, none jitted."""

    obs_dim: int
    act_dim: int
    cfg: CNPConfig = CNPConfig()

    @property
    def encoder(self) -> CNPEncoder:
        return CNPEncoder(self.cfg.encoder_hidden, self.cfg.latent_dim)

    @property
    def decoder(self) -> CNPDecoder:
        return CNPDecoder(self.obs_dim, self.cfg.decoder_hidden)

    def init(self, key: jax.Array, normalizer: Normalizer) -> CNPModel:
        enc_key, dec_key = jax.random.split(key)
        obs, action = jnp.zeros(self.obs_dim), jnp.zeros(self.act_dim)
        net = {
            "encoder": self.encoder.init(enc_key, obs, action, obs),
            "decoder": self.decoder.init(dec_key, obs, action, jnp.zeros(self.cfg.latent_dim)),
        }
        return CNPModel(net, normalizer)

    def _inputs(self, norm: Normalizer, obs, action):
        return (obs - norm.obs_mean) / norm.obs_std, (action - norm.action_mean) / norm.action_std

    def latent(self, model: CNPModel, context: ContextBatch) -> jax.Array:
        """Mean encoding of the valid transitions of ``context [N]`` -> ``[latent_dim]``."""
        norm = model.normalizer
        obs, action = self._inputs(norm, context.obs, context.action)
        delta = (context.next_obs - context.obs - norm.delta_mean) / norm.delta_std
        codes = self.encoder.apply(model.net["encoder"], obs, action, delta)
        weights = context.mask.astype(codes.dtype)[..., None]
        return jnp.sum(codes * weights, axis=-2) / jnp.maximum(jnp.sum(weights, axis=-2), 1.0)

    def _standardised_prediction(self, model: CNPModel, latent, obs, action):
        x_obs, x_action = self._inputs(model.normalizer, obs, action)
        latent = jnp.broadcast_to(latent, (*obs.shape[:-1], latent.shape[-1]))
        mu, sigma_raw = self.decoder.apply(model.net["decoder"], x_obs, x_action, latent)
        return mu, jax.nn.softplus(sigma_raw) + self.cfg.min_sigma

    def predict(self, model: CNPModel, latent: jax.Array, obs: jax.Array, action: jax.Array):
        """Next-observation Gaussian for ``obs [..., obs_dim]`` -> ``(mean, std)`` in obs units."""
        norm = model.normalizer
        mu, sigma = self._standardised_prediction(model, latent, obs, action)
        return obs + norm.delta_mean + norm.delta_std * mu, norm.delta_std * sigma

    def sample_next_obs(self, model: CNPModel, latent, key, obs, action) -> jax.Array:
        mean, std = self.predict(model, latent, obs, action)
        return mean + std * jax.random.normal(key, mean.shape, mean.dtype)

    def task_nll(self, model: CNPModel, context: ContextBatch, target: ContextBatch) -> jax.Array:
        """Mean NLL per target transition (standardised units) for one task -> []."""
        latent = self.latent(model, context)
        mu, sigma = self._standardised_prediction(model, latent, target.obs, target.action)
        norm = model.normalizer
        delta = (target.next_obs - target.obs - norm.delta_mean) / norm.delta_std
        nll = -gaussian_log_prob(mu, jnp.log(sigma), delta)
        return jnp.sum(jnp.where(target.mask, nll, 0.0)) / jnp.maximum(jnp.sum(target.mask), 1)

    def loss(self, model: CNPModel, batch: CNPBatch) -> jax.Array:
        """Mean over the batch's tasks of :meth:`task_nll` -> []."""
        return jnp.mean(jax.vmap(lambda c, t: self.task_nll(model, c, t))(batch.context, batch.target))


class DeviceDataset(NamedTuple):
    """Task batches on the device, valid transitions first: leaves ``[batches, M, ...]``."""

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    n_valid: jax.Array  # [batches] int32


def to_device_dataset(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray,
                      mask: np.ndarray) -> DeviceDataset:
    """Move ``[batches, M, ...]`` arrays to the device with each batch's valid rows first."""
    mask = np.asarray(mask, bool)
    order = np.argsort(~mask, axis=1, kind="stable")
    take = lambda x: jnp.asarray(np.take_along_axis(x, order[..., None], axis=1))
    n_valid = mask.sum(1).astype(np.int32)
    if np.any(n_valid == 0):
        raise ValueError("a task batch of the dataset holds no valid transition")
    return DeviceDataset(take(obs), take(action), take(next_obs), jnp.asarray(n_valid))


def sample_batch(key: jax.Array, data: DeviceDataset, cfg: CNPConfig) -> CNPBatch:
    """Random task batches, each with a random number of context tuples and random targets."""
    batch_key, ctx_key, tgt_key, size_key = jax.random.split(key, 4)
    rows = jax.random.randint(batch_key, (cfg.batch_tasks,), 0, data.obs.shape[0])
    n_valid = data.n_valid[rows]

    def draw(k, count):
        u = jax.random.uniform(k, (cfg.batch_tasks, count))
        cols = jnp.minimum((u * n_valid[:, None]).astype(jnp.int32), n_valid[:, None] - 1)
        pick = lambda x: x[rows[:, None], cols]
        return pick(data.obs), pick(data.action), pick(data.next_obs)

    n_context = jax.random.randint(size_key, (cfg.batch_tasks, 1), cfg.min_context, cfg.max_context + 1)
    context_mask = jnp.arange(cfg.max_context)[None, :] < n_context
    context = ContextBatch(*draw(ctx_key, cfg.max_context), context_mask)
    target = ContextBatch(*draw(tgt_key, cfg.n_targets), jnp.ones((cfg.batch_tasks, cfg.n_targets), bool))
    return CNPBatch(context, target)


def make_cnp_optimizer(cfg: CNPConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


@dataclasses.dataclass(frozen=True)
class CNPTrainer:
    """Pure CNP training: ``init``, ``step`` and ``run`` (a ``lax.scan`` of steps); not jitted."""

    cnp: CNP

    def init(self, key: jax.Array, normalizer: Normalizer) -> CNPTrainState:
        model = self.cnp.init(key, normalizer)
        return CNPTrainState(model, make_cnp_optimizer(self.cnp.cfg).init(model.net),
                             jnp.zeros((), jnp.int32))

    def step(self, state: CNPTrainState, key: jax.Array, data: DeviceDataset):
        batch = sample_batch(key, data, self.cnp.cfg)
        loss_of_net = lambda net: self.cnp.loss(state.model.replace(net=net), batch)
        loss, grads = jax.value_and_grad(loss_of_net)(state.model.net)
        finite = jnp.isfinite(loss) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)])
        )
        updates, opt_state = make_cnp_optimizer(self.cnp.cfg).update(grads, state.opt_state)
        net = optax.apply_updates(state.model.net, updates)
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
        new_state = CNPTrainState(
            state.model.replace(net=keep(net, state.model.net)),
            keep(opt_state, state.opt_state),
            state.step + 1,
        )
        return new_state, {"nll": loss, "update_skipped": ~finite}

    def run(self, state: CNPTrainState, key: jax.Array, data: DeviceDataset, n_steps: int):
        """``n_steps`` training steps -> ``(state, metrics [n_steps])``."""
        return jax.lax.scan(lambda s, k: self.step(s, k, data), state, jax.random.split(key, n_steps))

    def validation_nll(self, model: CNPModel, key: jax.Array, data: DeviceDataset) -> jax.Array:
        """Mean NLL over ``cfg.validation_batches`` batches drawn with ``key`` -> []."""
        keys = jax.random.split(key, self.cnp.cfg.validation_batches)
        return jnp.mean(jax.vmap(lambda k: self.cnp.loss(model, sample_batch(k, data, self.cnp.cfg)))(keys))
