"""MW-CNP: a Conditional Neural Process world model ``p(s' | s, a, r)``.

The encoder maps each context transition ``(s, a, s')`` to ``r_k``; the task latent is their mean;
the decoder maps ``[s_q, a_q] ++ r`` to a diagonal Gaussian over ``s'_q``. Inputs and the
predicted change ``s' - s`` are standardised with dataset statistics (:class:`Normalizer`, fixed
before training, never optimised): the mean is ``s + delta_mean + delta_std * mu_net`` and the
scale ``delta_std * (softplus(sigma_raw) + min_sigma)``. The loss is the Gaussian NLL of the
standardised targets, which differs from the NLL of ``s'`` by a constant.

A termination head (one more decoder output, a logit) predicts whether the transition ended the
episode, trained with binary cross-entropy on the dataset's ``done`` flags. Imagined rollouts end
when it exceeds ``termination_threshold`` or when the environment's own rule fires on the
predicted observation: the environment's rule alone cannot see a hidden state such as the true
cart-pole angle.

With ``rollout_steps = k > 1`` the loss also scores the model on its own predictions: from each
target transition it is stepped ``k - 1`` more times along the dataset's real actions of the same
episode, from its predicted next observation (the mean, plus ``rollout_noise`` times a
reparameterised sample of the predicted Gaussian), and the NLL of each real observation under the
prediction from the imagined one joins the loss, weighted by ``rollout_weight``, gradients
flowing through the whole rollout. Consecutive dataset rows ``j, j + 1`` belong to one episode
when ``next_obs[j] == obs[j + 1]`` and ``j`` did not end it (``DeviceDataset.run_length``).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mwcnp_jax.networks import CNPDecoder, CNPEncoder, gaussian_log_prob
from mwcnp_jax.numerics import guarded_update, masked_mean
from mwcnp_jax.ranges import check_ranges
from mwcnp_jax.sharding import Mesh, constrain

COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
STD_FLOOR = 1e-6  # the smallest standardisation scale; a change at the floor never varied


@dataclasses.dataclass(frozen=True)
class CNPConfig:
    """CNP sizes and training settings (defaults: DeepMind's CNP notebook sizes)."""

    encoder_hidden: tuple[int, ...] = (128, 128, 128)
    """Hidden layer widths of the encoder of one context transition (s, a, s')."""
    latent_dim: int = 128
    """Size of the task latent (the mean of the encoded context)."""
    decoder_hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of the decoder of (s, a, latent)."""
    min_sigma: float = 1e-3
    """Floor of the predicted standard deviation (in standardised units)."""
    learning_rate: float = 1e-3
    """Adam learning rate."""
    batch_tasks: int = 64
    """Logged task batches drawn per training step (context and targets come from one batch)."""
    min_context: int = 1
    """Fewest context transitions per training example (the count is drawn uniformly)."""
    max_context: int = 10
    """Most context transitions per training example."""
    n_targets: int = 32
    """Target transitions per training example, scored by the loss."""
    n_steps: int = 4000
    """Training steps."""
    steps_per_chunk: int = 500
    """Training steps per jitted chunk (one checkpoint and validation per chunk)."""
    validation_fraction: float = 0.05
    """Share of the dataset's task batches held out for the validation NLL (the last ones)."""
    validation_batches: int = 8
    """Batches averaged into each validation NLL."""
    termination_weight: float = 1.0
    """Weight of the termination head's cross-entropy in the loss."""
    termination_threshold: float = 0.5
    """An imagined rollout ends when the termination head's probability exceeds this."""
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    """The networks' computation dtype; parameters, the latent mean, the loss and Adam stay float32."""
    rollout_steps: int = 1
    """Prediction steps scored from each target: 1 is the one-step loss (the paper's); k > 1 also
    steps the model k - 1 times on its own predictions along the episode's real actions and
    scores the real observations there."""
    rollout_weight: float = 1.0
    """Weight of the mean NLL of the steps after the first (with ``rollout_steps`` > 1)."""
    rollout_noise: float = 0.0
    """Scale of the predicted standard deviation in the imagined states of the training rollout:
    0 follows the predicted mean, 1 samples the predicted Gaussian (reparameterised)."""

    RANGES: ClassVar[dict[str, str]] = {
        "encoder_hidden": "(0, inf)",
        "latent_dim": "(0, inf)",
        "decoder_hidden": "(0, inf)",
        "min_sigma": "(0, inf)",
        "learning_rate": "(0, inf)",
        "batch_tasks": "(0, inf)",
        "min_context": "(0, inf)",
        "max_context": "(0, inf)",
        "n_targets": "(0, inf)",
        "n_steps": "(0, inf)",
        "steps_per_chunk": "(0, inf)",
        "validation_fraction": "(0, 1)",
        "validation_batches": "(0, inf)",
        "termination_weight": "[0, inf)",
        "termination_threshold": "(0, 1)",
        "rollout_steps": "(0, inf)",
        "rollout_weight": "[0, inf)",
        "rollout_noise": "[0, inf)",
    }

    def __post_init__(self):
        check_ranges(self, self.RANGES, "cnp")
        if self.min_context > self.max_context:
            raise ValueError(f"cnp.min_context={self.min_context} exceeds cnp.max_context={self.max_context}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"cnp.compute_dtype must be one of {sorted(COMPUTE_DTYPES)}, got {self.compute_dtype!r}"
            )


@struct.dataclass
class Normalizer:
    """Standardisation statistics, each ``[dim]``."""

    obs_mean: jax.Array
    obs_std: jax.Array
    action_mean: jax.Array
    action_std: jax.Array
    delta_mean: jax.Array
    delta_std: jax.Array

    @classmethod
    def identity(cls, obs_dim: int, act_dim: int) -> Normalizer:
        """Zero means and unit scales (a placeholder of the right shapes, e.g. to restore into)."""
        z, o = jnp.zeros, jnp.ones
        return cls(z(obs_dim), o(obs_dim), z(act_dim), o(act_dim), z(obs_dim), o(obs_dim))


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


class RolloutBatch(NamedTuple):
    """The real steps after each target transition; leading axes ``[..., n_targets, rollout_steps - 1]``."""

    action: jax.Array  # [..., act_dim]: the real action of the step
    next_obs: jax.Array  # [..., obs_dim]: the real observation it led to
    mask: jax.Array  # bool: the step is in the target's episode
    noise: jax.Array  # [..., obs_dim]: standard normal draws for the imagined observation it starts from


class CNPBatch(NamedTuple):
    """A training batch: ``context`` ``[B, max_context]``, ``target`` ``[B, n_targets]`` and,
    with ``rollout_steps`` > 1, ``rollout`` ``[B, n_targets, rollout_steps - 1]``."""

    context: ContextBatch
    target: ContextBatch
    target_done: jax.Array  # [B, n_targets] bool: the target transition ended its episode
    rollout: RolloutBatch | None = None


def fit_normalizer(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray, mask: np.ndarray) -> Normalizer:
    """Statistics of the valid transitions; ``obs [..., d]`` with ``mask [...]``."""
    valid = np.asarray(mask, bool)
    stats = lambda x: (x[valid].mean(0), np.maximum(x[valid].std(0), STD_FLOOR))
    obs_mean, obs_std = stats(np.asarray(obs))
    action_mean, action_std = stats(np.asarray(action))
    delta_mean, delta_std = stats(np.asarray(next_obs) - np.asarray(obs))
    as_jnp = lambda x: jnp.asarray(x, jnp.float32)
    return Normalizer(*map(as_jnp, (obs_mean, obs_std, action_mean, action_std, delta_mean, delta_std)))


def clip_to_support(model: CNPModel, obs: jax.Array, n_std: float | jax.Array) -> jax.Array:
    """``obs [..., obs_dim]`` clipped to ``obs_mean +- n_std * obs_std`` of the dataset (``n_std``
    0 or less: unchanged)."""
    norm = model.normalizer
    low, high = norm.obs_mean - n_std * norm.obs_std, norm.obs_mean + n_std * norm.obs_std
    return jnp.where(n_std > 0, jnp.clip(obs, low, high), obs)


@dataclasses.dataclass(frozen=True)
class CNP:
    """The MW-CNP functions for one environment's dimensions; all pure, none jitted."""

    obs_dim: int
    act_dim: int
    cfg: CNPConfig = CNPConfig()

    @property
    def encoder(self) -> CNPEncoder:
        return CNPEncoder(self.cfg.encoder_hidden, self.cfg.latent_dim, self._dtype)

    @property
    def decoder(self) -> CNPDecoder:
        return CNPDecoder(self.obs_dim, self.cfg.decoder_hidden, self._dtype)

    @property
    def _dtype(self):
        return COMPUTE_DTYPES[self.cfg.compute_dtype]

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

    def _standardised_delta(self, norm: Normalizer, obs, next_obs):
        return (next_obs - obs - norm.delta_mean) / norm.delta_std

    def latent(self, model: CNPModel, context: ContextBatch) -> jax.Array:
        """Mean encoding of the valid transitions of ``context [N]`` -> ``[latent_dim]``."""
        norm = model.normalizer
        obs, action = self._inputs(norm, context.obs, context.action)
        delta = self._standardised_delta(norm, context.obs, context.next_obs)
        codes = self.encoder.apply(model.net["encoder"], obs, action, delta).astype(jnp.float32)
        weights = context.mask.astype(codes.dtype)[..., None]
        return jnp.sum(codes * weights, axis=-2) / jnp.maximum(jnp.sum(weights, axis=-2), 1.0)

    def _standardised_prediction(self, model: CNPModel, latent, obs, action):
        """``latent [..., latent_dim]`` broadcasts against ``obs [..., obs_dim]``'s leading axes."""
        x_obs, x_action = self._inputs(model.normalizer, obs, action)
        outputs = self.decoder.apply(model.net["decoder"], x_obs, x_action, latent)
        mu, sigma_raw, done_logit = (x.astype(jnp.float32) for x in outputs)
        return mu, jax.nn.softplus(sigma_raw) + self.cfg.min_sigma, done_logit

    @staticmethod
    def _change_scale(norm: Normalizer) -> jax.Array:
        """``delta_std``, but 0 where the change never varied in the data (a constant observation
        component, such as the reference cart-pole's velocities): predicted unchanged, so
        imagined rollouts cannot drift where the data never moved -> ``[obs_dim]``."""
        return jnp.where(norm.delta_std > STD_FLOOR, norm.delta_std, 0.0)

    def _step_obs(self, norm: Normalizer, obs: jax.Array, change: jax.Array) -> jax.Array:
        """The observation after ``obs`` for a standardised ``change`` -> ``obs.shape``."""
        return obs + norm.delta_mean + self._change_scale(norm) * change

    def predict(self, model: CNPModel, latent: jax.Array, obs: jax.Array, action: jax.Array):
        """Next-observation Gaussian for ``obs [..., obs_dim]`` -> ``(mean, std)`` in obs units."""
        norm = model.normalizer
        mu, sigma, _ = self._standardised_prediction(model, latent, obs, action)
        scale = self._change_scale(norm)
        return obs + norm.delta_mean + scale * mu, scale * sigma

    def termination_prob(self, model: CNPModel, latent, obs, action) -> jax.Array:
        """Predicted probability that the transition ends the episode -> ``obs.shape[:-1]``."""
        return jax.nn.sigmoid(self._standardised_prediction(model, latent, obs, action)[2])

    def sample_transition(self, model: CNPModel, latent, key, obs, action, noise_scale=1.0):
        """A sampled next observation and the predicted termination -> ``(next_obs, done)``.

        ``noise_scale`` scales the predicted standard deviation: 1 samples the predicted
        Gaussian, 0 returns its mean.
        """
        norm = model.normalizer
        mu, sigma, done_logit = self._standardised_prediction(model, latent, obs, action)
        noise = jax.random.normal(key, mu.shape, mu.dtype)
        next_obs = self._step_obs(norm, obs, mu + noise_scale * sigma * noise)
        return next_obs, jax.nn.sigmoid(done_logit) > self.cfg.termination_threshold

    def task_losses(
        self,
        model: CNPModel,
        context: ContextBatch,
        target: ContextBatch,
        target_done: jax.Array,
        rollout: RolloutBatch | None = None,
    ) -> tuple[jax.Array, ...]:
        """Mean NLL (standardised units) and termination cross-entropy per target -> ``([], [])``;
        with ``rollout`` ``[n_targets, k - 1]`` also the mean NLL of its valid steps
        (:meth:`rollout_nll`) -> ``([], [], [])``."""
        latent = self.latent(model, context)
        mu, sigma, done_logit = self._standardised_prediction(model, latent, target.obs, target.action)
        norm = model.normalizer
        delta = self._standardised_delta(norm, target.obs, target.next_obs)
        nll = -gaussian_log_prob(mu, jnp.log(sigma), delta)
        bce = optax.sigmoid_binary_cross_entropy(done_logit, target_done.astype(done_logit.dtype))
        one_step = masked_mean(nll, target.mask), masked_mean(bce, target.mask)
        if rollout is None:
            return one_step
        return (*one_step, self.rollout_nll(model, latent, target, mu, sigma, rollout))

    def rollout_nll(
        self,
        model: CNPModel,
        latent: jax.Array,
        target: ContextBatch,
        mu: jax.Array,
        sigma: jax.Array,
        rollout: RolloutBatch,
    ) -> jax.Array:
        """Mean NLL (standardised units) of the real observations of ``rollout [n, k - 1]`` over
        its valid steps of valid targets -> ``[]`` (0 where none is valid).

        From the standardised prediction ``mu, sigma [n, obs_dim]`` of ``target [n]``'s next
        observation, the model is stepped along ``rollout.action``, each imagined observation
        ``mean + rollout_noise * std * rollout.noise``; step ``i`` scores ``rollout.next_obs[:, i]``
        under the prediction from the imagined observation before it. Components whose change
        never varied (:meth:`_change_scale` 0) score only their predicted scale. The imagined
        observation stays at the last valid step's once the episode has ended.
        """
        norm = model.normalizer
        keep = norm.delta_std > STD_FLOOR

        def step(carry, xs):
            obs, mu, sigma = carry
            action, next_obs, valid, noise = xs
            imagined = self._step_obs(norm, obs, mu + self.cfg.rollout_noise * sigma * noise)
            imagined = jnp.where(valid[:, None], imagined, obs)
            mu, sigma, _ = self._standardised_prediction(model, latent, imagined, action)
            delta = jnp.where(keep, self._standardised_delta(norm, imagined, next_obs), mu)
            return (imagined, mu, sigma), -gaussian_log_prob(mu, jnp.log(sigma), delta)

        steps = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), tuple(rollout))  # [k - 1, n, ...]
        _, nll = jax.lax.scan(step, (target.obs, mu, sigma), steps)
        return masked_mean(nll, steps[2] & target.mask[None])

    def losses(self, model: CNPModel, batch: CNPBatch) -> tuple[jax.Array, jax.Array]:
        """Batch means of the one-step terms of :meth:`task_losses` -> ``(nll, termination_bce)``."""
        nll, bce = jax.vmap(lambda c, t, d: self.task_losses(model, c, t, d))(
            batch.context, batch.target, batch.target_done
        )
        return jnp.mean(nll), jnp.mean(bce)

    def loss(self, model: CNPModel, batch: CNPBatch) -> jax.Array:
        """The training objective: NLL plus ``termination_weight`` times the cross-entropy, plus
        ``rollout_weight`` times the batch mean of :meth:`rollout_nll` where ``batch.rollout`` is
        given and ``rollout_steps`` > 1."""
        if batch.rollout is None or self.cfg.rollout_steps == 1:
            nll, bce = self.losses(model, batch)
            return nll + self.cfg.termination_weight * bce
        nll, bce, multi = jax.vmap(lambda c, t, d, r: self.task_losses(model, c, t, d, r))(
            batch.context, batch.target, batch.target_done, batch.rollout
        )
        return (
            jnp.mean(nll)
            + self.cfg.termination_weight * jnp.mean(bce)
            + self.cfg.rollout_weight * jnp.mean(multi)
        )


class DeviceDataset(NamedTuple):
    """Task batches on the device, valid transitions first: leaves ``[batches, M, ...]``."""

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    done: jax.Array  # [batches, M] bool
    n_valid: jax.Array  # [batches] int32
    run_length: jax.Array  # [batches, M] int16: rows j, j + 1, ... of one episode from j (0: invalid)


def run_lengths(obs: np.ndarray, next_obs: np.ndarray, mask: np.ndarray, done: np.ndarray) -> np.ndarray:
    """How many rows of one episode start at each row of ``[batches, M, ...]`` arrays
    -> ``[batches, M]`` int16 (capped at its largest value; 0 where not ``mask``).

    Row ``j + 1`` continues row ``j``'s episode when both are valid, ``j`` did not end it and
    ``next_obs[j] == obs[j + 1]``.
    """
    continues = mask[:, :-1] & mask[:, 1:] & ~done[:, :-1] & np.all(next_obs[:, :-1] == obs[:, 1:], axis=-1)
    ends = np.concatenate([~continues, np.ones_like(mask[:, :1])], axis=1)
    index = np.arange(mask.shape[1])
    last = np.minimum.accumulate(np.where(ends, index, mask.shape[1])[:, ::-1], axis=1)[:, ::-1]
    cap = np.iinfo(np.int16).max
    return np.where(mask, np.minimum(last - index + 1, cap), 0).astype(np.int16)


def to_device_dataset(
    obs: np.ndarray,
    action: np.ndarray,
    next_obs: np.ndarray,
    mask: np.ndarray,
    done: np.ndarray | None = None,
) -> DeviceDataset:
    """Move ``[batches, M, ...]`` arrays to the device with each batch's valid rows first.

    ``done`` (default all False) flags the transitions that ended their episode.
    """
    mask = np.asarray(mask, bool)
    done = np.zeros_like(mask) if done is None else np.asarray(done, bool) & mask
    order = np.argsort(~mask, axis=1, kind="stable")
    take = lambda x: np.take_along_axis(x, order if x.ndim == 2 else order[..., None], axis=1)
    n_valid = mask.sum(1).astype(np.int32)
    if np.any(n_valid == 0):
        raise ValueError("a task batch of the dataset holds no valid transition")
    obs, action, next_obs, done, mask = map(take, (obs, action, next_obs, done, mask))
    arrays = (obs, action, next_obs, done, n_valid, run_lengths(obs, next_obs, mask, done))
    return DeviceDataset(*map(jnp.asarray, arrays))


def sample_batch(key: jax.Array, data: DeviceDataset, cfg: CNPConfig) -> CNPBatch:
    """Random task batches, each with a random number of context tuples and random targets, and
    with ``cfg.rollout_steps`` > 1 the real steps after each target (:func:`rollout_batch`)."""
    fields = (data.obs, data.action, data.next_obs, data.done)
    gather = lambda rows, cols: tuple(x[rows[:, None], cols] for x in fields)
    rollout = lambda k, rows, cols: rollout_batch(k, data, rows, cols, cfg)
    return sample_batch_with(key, gather, data.n_valid, data.obs.shape[0], cfg, rollout)


def rollout_batch(
    key: jax.Array, data: DeviceDataset, rows: jax.Array, cols: jax.Array, cfg: CNPConfig
) -> RolloutBatch:
    """The ``cfg.rollout_steps - 1`` rows after each target row ``cols [B, n]`` of the task
    batches ``rows [B]`` -> :class:`RolloutBatch` ``[B, n, rollout_steps - 1]``, valid while they
    continue the target's episode (:attr:`DeviceDataset.run_length`); the noise is drawn from
    ``key`` where ``cfg.rollout_noise`` > 0 (else zeros)."""
    offsets = jnp.arange(1, cfg.rollout_steps)
    at = jnp.minimum(cols[..., None] + offsets, data.obs.shape[1] - 1)  # [B, n, k - 1]
    task = rows[:, None, None]
    mask = offsets < data.run_length[rows[:, None], cols][..., None]
    shape = (*at.shape, data.obs.shape[-1])
    noise = jax.random.normal(key, shape) if cfg.rollout_noise > 0 else jnp.zeros(shape)
    return RolloutBatch(data.action[task, at], data.next_obs[task, at], mask, noise)


def sample_batch_with(
    key: jax.Array, gather, n_valid: jax.Array, n_rows: int, cfg: CNPConfig, rollout=None
) -> CNPBatch:
    """:func:`sample_batch`'s random draws with the gather left to
    ``gather(rows [B], cols [B, n]) -> (obs, action, next_obs, done)``, each ``[B, n, ...]``
    (``done`` bool), and with ``cfg.rollout_steps`` > 1 to
    ``rollout(key, rows, target_cols) -> RolloutBatch`` (``ValueError`` where it is not given)."""
    batch_key, ctx_key, tgt_key, size_key = jax.random.split(key, 4)
    rows = jax.random.randint(batch_key, (cfg.batch_tasks,), 0, n_rows)
    row_valid = n_valid[rows]

    def columns(k, count):
        u = jax.random.uniform(k, (cfg.batch_tasks, count))
        return jnp.minimum((u * row_valid[:, None]).astype(jnp.int32), row_valid[:, None] - 1)

    n_context = jax.random.randint(size_key, (cfg.batch_tasks, 1), cfg.min_context, cfg.max_context + 1)
    context_mask = jnp.arange(cfg.max_context)[None, :] < n_context
    context_obs, context_action, context_next_obs, _ = gather(rows, columns(ctx_key, cfg.max_context))
    context = ContextBatch(context_obs, context_action, context_next_obs, context_mask)
    target_cols = columns(tgt_key, cfg.n_targets)
    target_obs, target_action, target_next_obs, target_done = gather(rows, target_cols)
    target_mask = jnp.ones((cfg.batch_tasks, cfg.n_targets), bool)
    target = ContextBatch(target_obs, target_action, target_next_obs, target_mask)
    if cfg.rollout_steps == 1:
        return CNPBatch(context, target, target_done)
    if rollout is None:
        raise ValueError(f"cnp.rollout_steps={cfg.rollout_steps} needs the rows after each target")
    return CNPBatch(context, target, target_done, rollout(jax.random.fold_in(key, 4), rows, target_cols))


def make_cnp_optimizer(cfg: CNPConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.learning_rate)


@dataclasses.dataclass(frozen=True)
class CNPTrainer:
    """Pure CNP training: ``init``, ``step`` and ``run`` (a ``lax.scan`` of steps); not jitted.

    With a ``mesh`` each batch's task axis is sharded over its devices (data parallel).
    """

    cnp: CNP
    mesh: Mesh | None = None

    def init(self, key: jax.Array, normalizer: Normalizer) -> CNPTrainState:
        model = self.cnp.init(key, normalizer)
        return CNPTrainState(
            model, make_cnp_optimizer(self.cnp.cfg).init(model.net), jnp.zeros((), jnp.int32)
        )

    def step(self, state: CNPTrainState, key: jax.Array, data: DeviceDataset):
        """Draw one batch from ``data`` and take one guarded Adam step on it."""
        batch = constrain(sample_batch(key, data, self.cnp.cfg), self.mesh)
        return self.update(state, batch)

    def update(self, state: CNPTrainState, batch: CNPBatch):
        """One Adam step on ``CNP.loss`` of ``batch``, skipped when not finite."""
        loss_of_net = lambda net: self.cnp.loss(dataclasses.replace(state.model, net=net), batch)
        loss, grads = jax.value_and_grad(loss_of_net)(state.model.net)
        net, opt_state, skipped = guarded_update(
            make_cnp_optimizer(self.cnp.cfg), loss, grads, state.opt_state, state.model.net
        )
        new_state = CNPTrainState(dataclasses.replace(state.model, net=net), opt_state, state.step + 1)
        return new_state, {"loss": loss, "update_skipped": skipped}

    def run(self, state: CNPTrainState, key: jax.Array, data: DeviceDataset, n_steps: int):
        """``n_steps`` training steps -> ``(state, metrics [n_steps])``."""
        return jax.lax.scan(lambda s, k: self.step(s, k, data), state, jax.random.split(key, n_steps))

    def validation_losses(self, model: CNPModel, key: jax.Array, data: DeviceDataset):
        """Mean ``(nll, termination_bce)`` over ``cfg.validation_batches`` batches from ``key``."""
        keys = jax.random.split(key, self.cnp.cfg.validation_batches)
        nll, bce = jax.vmap(lambda k: self.cnp.losses(model, sample_batch(k, data, self.cnp.cfg)))(keys)
        return jnp.mean(nll), jnp.mean(bce)

    def validation_nll(self, model: CNPModel, key: jax.Array, data: DeviceDataset) -> jax.Array:
        """Mean NLL over ``cfg.validation_batches`` batches drawn with ``key`` -> []."""
        return self.validation_losses(model, key, data)[0]
