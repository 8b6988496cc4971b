"""NoRML: MAML with a learned pseudo-advantage, and the MAML / domain-randomisation variants.

One code path serves three variants (``NormlConfig.variant``):

* ``norml``: inner step on ``-mean(log pi(a|s) * A_psi(s, a, s'))``; the inner batch's rewards
  are never read.
* ``maml``: the same step with the real advantage (discounted return minus a linear baseline).
* ``dr``: no inner step (``theta' = theta``), plain policy gradient on the batch.

The inner step is ``theta' = theta - alpha * grad L_in + e``; ``alpha`` is a fixed scalar or a
learned per-parameter tree (Meta-SGD) and ``e`` a learned offset. The outer loss differentiates
through the inner gradient (second order), which is the only way ``psi``, ``alpha`` and ``e``
receive gradients. Rollout data enters every loss as a constant: the outer loss is a score-function
(REINFORCE) estimator, so its samples are collected first and passed in.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import ClassVar, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from mwcnp_jax.diagnostics import flat_groups, meta_diagnostics
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.networks import ACTIVATIONS, Activation, GaussianPolicy, PseudoAdvantage, gaussian_log_prob
from mwcnp_jax.numerics import guarded_update, keep_if, masked_mean
from mwcnp_jax.ranges import check_ranges
from mwcnp_jax.rollout import SAMPLERS, Transition, batched_real_rollouts, mean_episode_return, physics_counts
from mwcnp_jax.sharding import Mesh, constrain

Variant = Literal["norml", "maml", "dr"]
VARIANTS: tuple[str, ...] = typing.get_args(Variant)
LR_SCHEDULES = ("linear", "constant", "cosine")
PHASES_PER_BATCH = 2  # rollout phases of a task batch: pre-update (inner) and post-update (outer)


@dataclasses.dataclass(frozen=True)
class NormlConfig:
    """Static NoRML hyperparameters (defaults: the reference point-agent NORML config)."""

    variant: Variant = "norml"
    """norml: inner step on the learned pseudo-advantage; maml: on the real advantage; dr: no
    inner step (domain randomisation)."""
    gamma: float = 0.9
    """Discount factor of the returns and advantages."""
    inner_lr: float = 10.0
    """Inner-step learning rate alpha (the initial value when it is learned)."""
    learn_inner_lr: bool = False
    """Meta-learn one inner learning rate per policy parameter (Meta-SGD)."""
    use_offset: bool = True
    """Add the learned offset e to the inner step: theta' = theta - alpha * grad + e."""
    outer_lr: float = 6e-3
    """Adam learning rate of the outer (meta) update (the schedule's peak)."""
    lr_schedule: Literal["linear", "constant", "cosine"] = "linear"
    """The outer rate over the run's Adam steps: decayed linearly to 0 (the reference), constant,
    or cosine-decayed to 0."""
    lr_warmup_iterations: int = 0
    """Iterations over which the outer rate first rises linearly from 0 to outer_lr."""
    outer_epochs: int = 1
    """Epochs K of the outer objective per iteration on the iteration's batch. 1: one step of the
    policy gradient (the reference); K > 1: K epochs of the clipped surrogate, the inner step and
    the adapted policy's log-probabilities recomputed each epoch (second order)."""
    outer_minibatches: int = 1
    """Minibatches over the iteration's tasks per epoch, an Adam step each (a fresh split of the
    tasks every epoch); tasks_per_iteration must divide by it."""
    clip_ratio: float = 0.2
    """The surrogate's clip: the adapted policy's probability ratio to the sampling one is clipped
    to [1 - clip_ratio, 1 + clip_ratio] (used when outer_epochs or outer_minibatches > 1)."""
    target_kl: float = 0.0
    """Stop an iteration's remaining outer steps once the approximate KL of the adapted policies to
    the sampling ones exceeds this; 0 never stops."""
    log_std_init: float = -0.75
    """Initial log standard deviation of the Gaussian policy (state-independent, learned)."""
    log_std_floor: float | None = None
    """The policy's log standard deviation never goes below this (before and after the inner
    step); None: no floor."""
    n_iterations: int = 1000
    """Meta-training iterations (outer updates)."""
    tasks_per_iteration: int = 10
    """Training tasks drawn per iteration."""
    rollouts_per_task: int = 25
    """Rollouts per task in each phase (pre-update and post-update)."""
    policy_hidden: tuple[int, ...] = (50, 50)
    """Hidden layer widths of the policy network."""
    policy_activation: Activation = "tanh"
    """Activation between the policy's hidden layers."""
    advantage_hidden: tuple[int, ...] = (50, 50)
    """Hidden layer widths of the pseudo-advantage network A_psi(s, a, s')."""
    advantage_activation: Activation = "tanh"
    """Activation between the pseudo-advantage network's hidden layers."""
    baseline_ridge: float = 1e-5
    """Ridge penalty of the linear value baseline of the real advantage."""
    whiten_advantages: bool = False
    """Standardise the advantages of each batch to zero mean and unit variance."""
    max_grad_norm: float = 0.0
    """Clip the outer gradient to this global norm; 0 disables clipping."""
    offset_lr_scale: float = 1.0
    """The offset e's outer learning rate as a multiple of outer_lr."""
    log_rollouts_per_phase: int = 0
    """Rollouts per phase kept in the dataset log; 0 keeps all."""
    log_every_iterations: int = 1
    """Log the task batches of every k-th meta-iteration (iterations k-1, 2k-1, ...) to the dataset."""
    log_dtype: Literal["float32", "float16"] = "float32"
    """Storage dtype of the dataset's observations and actions."""
    sampler: Literal["episode", "window"] = "episode"
    """How each of the rollouts_per_task slots is sampled (meta-training, the dataset, ORACLE):
    one episode, or the reference's fixed window of horizon steps with resets, completed episodes
    only (mwcnp_jax.rollout)."""

    RANGES: ClassVar[dict[str, str]] = {
        "gamma": "(0, 1]",
        "inner_lr": "[0, inf)",
        "outer_lr": "(0, inf)",
        "lr_warmup_iterations": "[0, inf)",
        "outer_epochs": "(0, inf)",
        "outer_minibatches": "(0, inf)",
        "clip_ratio": "(0, inf)",
        "target_kl": "[0, inf)",
        "log_std_init": "(-inf, inf)",
        "n_iterations": "(0, inf)",
        "tasks_per_iteration": "(0, inf)",
        "rollouts_per_task": "(0, inf)",
        "policy_hidden": "(0, inf)",
        "advantage_hidden": "(0, inf)",
        "baseline_ridge": "[0, inf)",
        "max_grad_norm": "[0, inf)",
        "log_rollouts_per_phase": "[0, inf)",
        "offset_lr_scale": "(0, inf)",
        "log_every_iterations": "(0, inf)",
    }

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown NoRML variant {self.variant!r}; choose one of {VARIANTS}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"norml.sampler must be one of {tuple(SAMPLERS)}, got {self.sampler!r}")
        for name in ("policy_activation", "advantage_activation"):
            if getattr(self, name) not in ACTIVATIONS:
                raise ValueError(
                    f"unknown {name} {getattr(self, name)!r}; choose one of {tuple(ACTIVATIONS)}"
                )
        check_ranges(self, self.RANGES, "norml")
        if self.log_rollouts_per_phase > self.rollouts_per_task:
            raise ValueError(
                f"log_rollouts_per_phase must be in [0, rollouts_per_task={self.rollouts_per_task}]"
                f", got {self.log_rollouts_per_phase}"
            )
        if self.log_dtype not in ("float32", "float16"):
            raise ValueError(f"log_dtype must be float32 or float16, got {self.log_dtype!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"norml.lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        if self.tasks_per_iteration % self.outer_minibatches:
            raise ValueError(
                f"norml.outer_minibatches={self.outer_minibatches} must divide "
                f"norml.tasks_per_iteration={self.tasks_per_iteration}"
            )
        if self.lr_warmup_iterations >= self.n_iterations and self.lr_warmup_iterations:
            raise ValueError(
                f"norml.lr_warmup_iterations must be below norml.n_iterations={self.n_iterations}, "
                f"got {self.lr_warmup_iterations}"
            )
        if self.log_std_floor is not None and not math.isfinite(self.log_std_floor):
            raise ValueError(f"norml.log_std_floor must be finite or None, got {self.log_std_floor}")

    @property
    def outer_steps_per_iteration(self) -> int:
        """Adam steps per meta-iteration: ``outer_epochs * outer_minibatches``."""
        return self.outer_epochs * self.outer_minibatches

    @property
    def clipped_surrogate(self) -> bool:
        """Whether the outer update is the clipped surrogate (more than one step per iteration)."""
        return self.outer_steps_per_iteration > 1

    @property
    def logged_rollouts_per_phase(self) -> int:
        return self.log_rollouts_per_phase or self.rollouts_per_task

    @property
    def logged_rollouts_per_batch(self) -> int:
        """Rollouts one task batch adds to the dataset: both phases' logged rollouts."""
        return PHASES_PER_BATCH * self.logged_rollouts_per_phase


# The reference configurations (google-research/norml, its config module), keyed
# "<env>_<algorithm>" with the algorithms the NoRML paper compares: DR (no inner step), MAML (the
# real advantage in the inner step), MAML_OFFSET (MAML with the offset e), MAML_LAF (the learned
# advantage A_psi, no offset) and NORML (A_psi and e).
REFERENCE_CONFIGS: dict[str, NormlConfig] = {
    "point_norml": NormlConfig(),
    "point_maml": NormlConfig(
        variant="maml",
        inner_lr=0.02,
        learn_inner_lr=True,
        outer_lr=7e-3,
        log_std_init=-3.0,
        use_offset=False,
    ),
    "point_maml_offset": NormlConfig(
        variant="maml",
        inner_lr=0.1,
        learn_inner_lr=True,
        outer_lr=3e-3,
        log_std_init=-3.0,
    ),
    "point_maml_laf": NormlConfig(inner_lr=0.7, outer_lr=6e-4, log_std_init=-3.25, use_offset=False),
    "cartpole_dr": NormlConfig(
        variant="dr",
        gamma=0.97,
        inner_lr=0.0,
        outer_lr=2e-4,
        log_std_init=-4.0,
        use_offset=False,
    ),
    "cartpole_maml": NormlConfig(
        variant="maml",
        gamma=0.97,
        inner_lr=1e-2,
        learn_inner_lr=True,
        outer_lr=1e-2,
        log_std_init=-0.5,
        use_offset=False,
    ),
    "cartpole_maml_offset": NormlConfig(
        variant="maml",
        gamma=0.97,
        inner_lr=0.1,
        learn_inner_lr=True,
        outer_lr=4e-4,
        log_std_init=-3.5,
    ),
    "cartpole_maml_laf": NormlConfig(
        gamma=0.97,
        inner_lr=1e-5,
        learn_inner_lr=True,
        outer_lr=3e-3,
        log_std_init=-0.5,
        use_offset=False,
    ),
    "cartpole_norml": NormlConfig(
        gamma=0.97,
        inner_lr=7e-4,
        learn_inner_lr=True,
        outer_lr=3e-4,
        log_std_init=-3.5,
    ),
}

# The fields in which the reference configs of one environment differ: the algorithm. Sizes
# (iterations, tasks, rollouts), networks and logging are the experiment's.
ALGORITHM_FIELDS = (
    "variant",
    "gamma",
    "inner_lr",
    "learn_inner_lr",
    "use_offset",
    "outer_lr",
    "log_std_init",
)


def with_reference_algorithm(cfg: NormlConfig, name: str, env_name: str) -> NormlConfig:
    """``cfg`` with the :data:`ALGORITHM_FIELDS` of ``REFERENCE_CONFIGS[name]``, which must be a
    config of environment ``env_name``; refuses any other name with a one-line ``ValueError``."""
    own = [key for key in REFERENCE_CONFIGS if key.split("_", 1)[0] == env_name]
    if name not in own:
        raise ValueError(
            f"unknown NoRML config {name!r} for {env_name}; choose one of "
            f"{', '.join(own) or '(none: set the norml.* fields)'}"
        )
    reference = REFERENCE_CONFIGS[name]
    return dataclasses.replace(cfg, **{field: getattr(reference, field) for field in ALGORITHM_FIELDS})


@struct.dataclass
class MetaParams:
    """Everything meta-learned: ``theta`` (policy), ``psi`` (advantage), ``alpha``, ``e``."""

    policy: dict
    advantage: dict
    inner_lr: jax.Array | dict  # [] when fixed, a tree like ``policy`` when learned
    offset: dict  # a tree like ``policy``; zero and unused unless ``use_offset``


@struct.dataclass
class MetaTrainState:
    params: MetaParams
    opt_state: optax.OptState
    iteration: jax.Array  # [] int32
    skipped_updates: jax.Array  # [] int32: updates dropped for a non-finite gradient


class TaskBatchLog(NamedTuple):
    """The transitions one meta-iteration logs, grouped per task: ``[tasks, R, T, ...]``.

    ``R = cfg.logged_rollouts_per_batch``: both phases' logged rollouts, pre-update ones first.
    """

    obs: jax.Array
    action: jax.Array
    next_obs: jax.Array
    mask: jax.Array
    done: jax.Array  # the transition ended its episode (and is valid)
    task_id: jax.Array  # [tasks] int32


@dataclasses.dataclass(frozen=True)
class Networks:
    """The two NoRML modules for one environment and config."""

    policy: GaussianPolicy
    advantage: PseudoAdvantage

    def log_prob(self, policy_params, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``log pi(a|s)`` for ``obs [..., obs_dim]``, ``action [..., act_dim]`` -> ``[...]``."""
        mean, log_std = self.policy.apply(policy_params, obs)
        return gaussian_log_prob(mean, log_std, action)

    def act_fn(self, policy_params):
        """The stochastic policy as ``(key, obs [obs_dim]) -> action [act_dim]``."""

        def act(key, obs):
            mean, log_std = self.policy.apply(policy_params, obs)
            return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)

        return act

    def pseudo_advantage(self, advantage_params, batch: Transition) -> jax.Array:
        """``A_psi(s, a, s')`` of every transition -> ``batch.reward.shape``."""
        return self.advantage.apply(advantage_params, batch.obs, batch.action, batch.next_obs)


def make_networks(env: Environment, cfg: NormlConfig) -> Networks:
    return Networks(
        policy=GaussianPolicy(
            env.act_dim, cfg.policy_hidden, cfg.policy_activation, cfg.log_std_init, cfg.log_std_floor
        ),
        advantage=PseudoAdvantage(cfg.advantage_hidden, cfg.advantage_activation),
    )


def init_meta_params(key: jax.Array, env: Environment, cfg: NormlConfig) -> MetaParams:
    nets = make_networks(env, cfg)
    policy_key, advantage_key = jax.random.split(key)
    obs = jnp.zeros(env.obs_dim)
    action = jnp.zeros(env.act_dim)
    policy = nets.policy.init(policy_key, obs)
    advantage = nets.advantage.init(advantage_key, obs, action, obs)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, policy)
    if cfg.learn_inner_lr:
        inner_lr = jax.tree_util.tree_map(lambda p: jnp.full_like(p, cfg.inner_lr), policy)
    else:
        inner_lr = jnp.asarray(cfg.inner_lr, jnp.float32)
    return MetaParams(policy, advantage, inner_lr, zeros)


def discounted_returns(
    rewards: jax.Array, mask: jax.Array, gamma: float, starts: jax.Array | None = None
) -> jax.Array:
    """Reward-to-go ``G_t = r_t + gamma G_{t+1}`` over valid steps, ``[..., T] -> [..., T]``.

    ``starts [..., T]`` marks the steps that begin an episode: no return flows back across them
    (one row may hold several episodes); ``None``: one episode per row.
    """
    rewards = jnp.where(mask, rewards, 0.0)
    starts = jnp.zeros(rewards.shape, bool) if starts is None else starts
    # the return of step t continues into step t + 1 unless t + 1 starts an episode
    continues = jnp.concatenate([~starts[..., 1:], jnp.zeros_like(starts[..., :1])], axis=-1)

    def body(future, step):
        reward, goes_on = step
        value = reward + jnp.where(goes_on, gamma * future, 0.0)
        return value, value

    moved = lambda x: jnp.moveaxis(x, -1, 0)
    _, returns = jax.lax.scan(
        body, jnp.zeros(rewards.shape[:-1]), (moved(rewards), moved(continues)), reverse=True
    )
    return jnp.moveaxis(returns, 0, -1)


def baseline_features(obs: jax.Array, time: jax.Array, horizon: int) -> jax.Array:
    """``[s, s^2, s^3, t/L, (t/L)^2, (t/L)^3, 1]`` for ``obs [R, T, d]`` and the steps' indices in
    their episodes ``time [R, T]`` -> ``[R, T, 3d + 4]``."""
    time = (time.astype(obs.dtype) / horizon)[..., None]
    return jnp.concatenate([obs, obs**2, obs**3, time, time**2, time**3, jnp.ones_like(time)], axis=-1)


def linear_baseline(
    obs: jax.Array, time: jax.Array, returns: jax.Array, mask: jax.Array, horizon: int, ridge: float
) -> jax.Array:
    """Ridge-regression value baseline fitted to one task's rollouts.

    ``obs [R, T, d]``, ``time, returns, mask [R, T]`` -> baseline values ``[R, T]``; falls back
    to 0 if the fit is not finite. A feature that is constant over the valid steps (a constant
    observation component, as the reference cart-pole's hidden velocities) duplicates the
    intercept; in float32 the tiny ridge cannot keep that system solvable, so such features are
    left out of the fit (coefficient 0).
    """
    features = baseline_features(obs, time, horizon)
    valid = mask[..., None]
    highest = jnp.max(jnp.where(valid, features, -jnp.inf), axis=(0, 1))
    lowest = jnp.min(jnp.where(valid, features, jnp.inf), axis=(0, 1))
    intercept = jnp.arange(features.shape[-1]) == features.shape[-1] - 1
    features = jnp.where((highest > lowest) | intercept, features, 0.0)
    x = jnp.where(valid, features, 0.0).reshape(-1, features.shape[-1])
    y = jnp.where(mask, returns, 0.0).reshape(-1)
    gram = x.T @ x + ridge * jnp.eye(x.shape[-1], dtype=x.dtype)
    coef = jnp.linalg.solve(gram, x.T @ y)
    coef = jnp.where(jnp.all(jnp.isfinite(coef)), coef, 0.0)
    return features @ coef


def real_advantages(batch: Transition, cfg: NormlConfig, horizon: int) -> jax.Array:
    """Discounted return minus the linear baseline for one task's ``batch [R, T]`` -> ``[R, T]``."""
    returns = discounted_returns(batch.reward, batch.mask, cfg.gamma, batch.time == 0)
    advantages = returns - linear_baseline(
        batch.obs, batch.time, returns, batch.mask, horizon, cfg.baseline_ridge
    )
    if cfg.whiten_advantages:
        mean = masked_mean(advantages, batch.mask)
        std = jnp.sqrt(masked_mean((advantages - mean) ** 2, batch.mask))
        advantages = (advantages - mean) / (std + 1e-8)
    return jnp.where(batch.mask, advantages, 0.0)


def policy_gradient_loss(nets: Networks, policy_params, batch: Transition, weights: jax.Array) -> jax.Array:
    """``-mean(log pi(a|s) * w)`` over the valid transitions of ``batch`` (weights constant)."""
    log_prob = nets.log_prob(policy_params, batch.obs, batch.action)
    return -masked_mean(log_prob * jax.lax.stop_gradient(weights), batch.mask)


class InnerStep(NamedTuple):
    """The parts of one inner step, ``theta' = theta - step + offset`` (trees like ``policy``)."""

    step: dict  # alpha * grad L_in (zeros for DR)
    offset: dict  # e (zeros when the config has no offset, and for DR)
    weights: jax.Array  # [R, T] the inner loss's advantages: A_psi (NoRML), the real one (MAML), 0 (DR)


def inner_step(
    nets: Networks, cfg: NormlConfig, params: MetaParams, batch: Transition, horizon: int
) -> InnerStep:
    """The inner step's data term and offset from one task's ``batch [R, T]``.

    Differentiable in ``params`` (second order): ``A_psi`` is kept inside the inner loss.
    """
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params.policy)
    if cfg.variant == "dr":
        return InnerStep(zeros, zeros, jnp.zeros_like(batch.reward))
    if cfg.variant == "norml":
        # written out rather than policy_gradient_loss, which stops the gradient to the weights:
        # here it must reach A_psi's parameters (the outer gradient trains them through this step)
        weights = nets.pseudo_advantage(params.advantage, batch)
        inner_loss = lambda p: -masked_mean(nets.log_prob(p, batch.obs, batch.action) * weights, batch.mask)
    else:
        weights = real_advantages(batch, cfg, horizon)
        inner_loss = lambda p: policy_gradient_loss(nets, p, batch, weights)
    grads = jax.grad(inner_loss)(params.policy)
    lr = params.inner_lr if cfg.learn_inner_lr else jax.lax.stop_gradient(params.inner_lr)
    if not isinstance(lr, dict):
        lr = jax.tree_util.tree_map(lambda _: lr, params.policy)
    step = jax.tree_util.tree_map(lambda a, g: a * g, lr, grads)
    return InnerStep(step, params.offset if cfg.use_offset else zeros, weights)


def apply_inner_step(policy: dict, parts: InnerStep) -> dict:
    """``theta - step + offset``."""
    return jax.tree_util.tree_map(lambda p, s, e: p - s + e, policy, parts.step, parts.offset)


def inner_update(nets: Networks, cfg: NormlConfig, params: MetaParams, batch: Transition, horizon: int):
    """One inner step from one task's ``batch [R, T]`` -> adapted policy params ``theta'``."""
    return apply_inner_step(params.policy, inner_step(nets, cfg, params, batch, horizon))


def outer_loss(
    nets: Networks,
    cfg: NormlConfig,
    params: MetaParams,
    inner_batch: Transition,
    outer_batch: Transition,
    horizon: int,
) -> jax.Array:
    """Mean over tasks of the post-update policy-gradient loss; batches ``[tasks, R, T]``."""

    def one_task(inner, outer):
        adapted = inner_update(nets, cfg, params, inner, horizon)
        return policy_gradient_loss(nets, adapted, outer, real_advantages(outer, cfg, horizon))

    return jnp.mean(jax.vmap(one_task)(inner_batch, outer_batch))


class SampledOuterBatch(NamedTuple):
    """What the clipped surrogate reads of the outer phase, fixed at sampling time (``[tasks, R, T]``)."""

    log_prob: jax.Array  # log pi_theta'(a|s) of the adapted policy that sampled the actions
    advantages: jax.Array  # the real advantages (discounted return minus the baseline)


class SurrogateStats(NamedTuple):
    """Per-step statistics of the clipped surrogate, means over the step's tasks."""

    clip_fraction: jax.Array  # [] share of valid transitions with |ratio - 1| > clip_ratio
    approx_kl: jax.Array  # [] mean of (ratio - 1) - log ratio, an estimate of KL(old || new)


def clipped_outer_loss(
    nets: Networks,
    cfg: NormlConfig,
    params: MetaParams,
    inner_batch: Transition,
    outer_batch: Transition,
    sampled: SampledOuterBatch,
    horizon: int,
) -> tuple[jax.Array, SurrogateStats]:
    """The clipped surrogate of the post-update policy, mean over tasks; batches ``[tasks, R, T]``.

    Each task's inner step is recomputed from ``params`` (second order), and the adapted policy's
    probability ratio to the sampling one, ``exp(log pi_theta'(a|s) - sampled.log_prob)``, enters
    ``-mean(min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A))`` with ``eps = cfg.clip_ratio``.
    -> ``(loss [], stats)``.
    """

    def one_task(inner, outer, old_log_prob, advantages):
        adapted = inner_update(nets, cfg, params, inner, horizon)
        log_ratio = jnp.where(outer.mask, nets.log_prob(adapted, outer.obs, outer.action) - old_log_prob, 0.0)
        ratio = jnp.exp(log_ratio)
        clipped = jnp.clip(ratio, 1.0 - cfg.clip_ratio, 1.0 + cfg.clip_ratio)
        surrogate = jnp.minimum(ratio * advantages, clipped * advantages)
        stats = SurrogateStats(
            masked_mean((jnp.abs(ratio - 1.0) > cfg.clip_ratio).astype(jnp.float32), outer.mask),
            masked_mean(jax.lax.stop_gradient((ratio - 1.0) - log_ratio), outer.mask),
        )
        return -masked_mean(surrogate, outer.mask), stats

    losses, stats = jax.vmap(one_task)(inner_batch, outer_batch, sampled.log_prob, sampled.advantages)
    return jnp.mean(losses), jax.tree_util.tree_map(jnp.mean, stats)


class OuterUpdate(NamedTuple):
    """The result of one iteration's outer update."""

    params: MetaParams
    opt_state: optax.OptState
    skipped: jax.Array  # [] bool: a step was dropped for a non-finite loss or gradient
    loss: jax.Array  # [] the first step's loss
    grad_norm: jax.Array  # [] the first step's gradient norm
    metrics: dict  # per-epoch statistics of the clipped surrogate; empty for one step


def policy_gradient_update(nets, cfg, optimizer, state: MetaTrainState, inner_batch, outer_batch, horizon):
    """The reference's outer update: one Adam step on :func:`outer_loss` -> :class:`OuterUpdate`."""
    loss, grads = jax.value_and_grad(lambda p: outer_loss(nets, cfg, p, inner_batch, outer_batch, horizon))(
        state.params
    )
    params, opt_state, skipped = guarded_update(optimizer, loss, grads, state.opt_state, state.params)
    return OuterUpdate(params, opt_state, skipped, loss, optax.tree_utils.tree_norm(grads), {})


def clipped_surrogate_update(
    nets, cfg, optimizer, state: MetaTrainState, inner_batch, outer_batch, adapted, key, horizon
):
    """``cfg.outer_epochs`` epochs of ``cfg.outer_minibatches`` Adam steps on
    :func:`clipped_outer_loss` over the iteration's batches ``[tasks, R, T]``; ``adapted``: the
    sampling policies ``theta'`` ``[tasks]``; ``key`` splits the tasks into minibatches. With
    ``cfg.target_kl`` a step whose approximate KL exceeds it and every later step are not taken.
    -> :class:`OuterUpdate`, whose metrics hold ``clip_fraction/epoch_<k>``,
    ``approx_kl/epoch_<k>`` (means over the epoch's minibatches, measured before each step) and
    ``outer_steps_taken``."""
    log_prob = jax.vmap(nets.log_prob)(adapted, outer_batch.obs, outer_batch.action)
    advantages = jax.vmap(lambda b: real_advantages(b, cfg, horizon))(outer_batch)
    sampled = jax.lax.stop_gradient(SampledOuterBatch(log_prob, advantages))
    per_minibatch = cfg.tasks_per_iteration // cfg.outer_minibatches
    take = lambda tree, rows: jax.tree_util.tree_map(lambda x: x[rows], tree)

    def minibatch_step(carry, rows):
        params, opt_state, stopped, skipped = carry
        (loss, stats), grads = jax.value_and_grad(
            lambda p: clipped_outer_loss(
                nets, cfg, p, take(inner_batch, rows), take(outer_batch, rows), take(sampled, rows), horizon
            ),
            has_aux=True,
        )(params)
        if cfg.target_kl > 0:
            stopped = stopped | (stats.approx_kl > cfg.target_kl)
        new_params, new_opt_state, step_skipped = guarded_update(optimizer, loss, grads, opt_state, params)
        carry = (
            keep_if(stopped, params, new_params),
            keep_if(stopped, opt_state, new_opt_state),
            stopped,
            skipped | (step_skipped & ~stopped),
        )
        return carry, (loss, optax.tree_utils.tree_norm(grads), stats, ~stopped)

    def epoch(carry, epoch_key):
        order = jax.random.permutation(epoch_key, cfg.tasks_per_iteration)
        return jax.lax.scan(minibatch_step, carry, order.reshape(cfg.outer_minibatches, per_minibatch))

    start = (state.params, state.opt_state, jnp.zeros((), bool), jnp.zeros((), bool))
    (params, opt_state, _, skipped), (loss, grad_norm, stats, taken) = jax.lax.scan(
        epoch, start, jax.random.split(key, cfg.outer_epochs)
    )
    metrics: dict[str, jax.Array] = {"outer_steps_taken": jnp.sum(taken).astype(jnp.int32)}
    for k in range(cfg.outer_epochs):
        metrics[f"clip_fraction/epoch_{k}"] = jnp.mean(stats.clip_fraction[k])
        metrics[f"approx_kl/epoch_{k}"] = jnp.mean(stats.approx_kl[k])
    return OuterUpdate(params, opt_state, skipped, loss[0, 0], grad_norm[0, 0], metrics)


def convergence_metrics(
    cfg: NormlConfig, policy, initial_policy, iteration: jax.Array
) -> dict[str, jax.Array]:
    """How far the meta-policy has moved, beside how far Adam could have moved it.

    ``policy``: ``theta`` after the iteration's update; ``initial_policy``: ``theta_0``, or None to
    leave the distances out; ``iteration``: the iteration's index. -> ``outer_lr`` (the rate of the
    iteration's first step), ``summed_lr`` (:func:`summed_outer_lr` at the iteration) and per policy
    group (:func:`mwcnp_jax.diagnostics.flat_groups`) ``moved_rms/<group>``, ``moved_max/<group>``:
    the RMS and the largest absolute coordinate of ``theta - theta_0``.
    """
    schedule = outer_lr_schedule(cfg)
    summed = jnp.asarray(summed_outer_lr(cfg), jnp.float32)
    out = {
        "outer_lr": jnp.asarray(schedule(iteration * cfg.outer_steps_per_iteration), jnp.float32),
        "summed_lr": summed[jnp.clip(iteration, 0, cfg.n_iterations - 1)],
    }
    if initial_policy is not None:
        moved = flat_groups(jax.tree_util.tree_map(jnp.subtract, policy, initial_policy))
        for group, values in moved.items():
            out[f"moved_rms/{group}"] = jnp.sqrt(jnp.mean(values**2))
            out[f"moved_max/{group}"] = jnp.max(jnp.abs(values))
    return out


def _offset_only(params: MetaParams) -> MetaParams:
    """A mask like ``params``: True on the offset's leaves."""
    flags = lambda tree, flag: jax.tree_util.tree_map(lambda _: flag, tree)
    return MetaParams(
        flags(params.policy, False),
        flags(params.advantage, False),
        flags(params.inner_lr, False),
        flags(params.offset, True),
    )


def outer_lr_schedule(cfg: NormlConfig) -> optax.Schedule:
    """The outer learning rate as a function of the Adam step count, over the run's
    ``n_iterations * outer_steps_per_iteration`` steps: ``cfg.lr_schedule`` after a linear warmup
    of ``cfg.lr_warmup_iterations`` iterations (none by default)."""
    steps = cfg.outer_steps_per_iteration
    total = cfg.n_iterations * steps
    warmup = cfg.lr_warmup_iterations * steps
    if cfg.lr_schedule == "constant":
        decay = optax.constant_schedule(cfg.outer_lr)
    elif cfg.lr_schedule == "cosine":
        decay = optax.cosine_decay_schedule(cfg.outer_lr, total - warmup)
    else:
        decay = optax.linear_schedule(cfg.outer_lr, 0.0, total - warmup)
    if not warmup:
        return decay
    return optax.join_schedules([optax.linear_schedule(0.0, cfg.outer_lr, warmup), decay], [warmup])


def summed_outer_lr(cfg: NormlConfig) -> np.ndarray:
    """``[n_iterations]``: the sum of the outer rates of every Adam step up to the end of each
    iteration, the most any parameter can have moved from its initial value under Adam (whose
    steps are at most about the rate per coordinate)."""
    steps = np.arange(cfg.n_iterations * cfg.outer_steps_per_iteration)
    with jax.ensure_compile_time_eval():  # a constant, also when called inside a trace
        # broadcast: a constant schedule returns one value whatever the step
        rates = np.broadcast_to(np.asarray(outer_lr_schedule(cfg)(steps)), steps.shape)
    per_iteration = cfg.outer_steps_per_iteration
    return np.cumsum(rates, dtype=np.float64)[per_iteration - 1 :: per_iteration]


def make_optimizer(cfg: NormlConfig) -> optax.GradientTransformation:
    """Adam at :func:`outer_lr_schedule`; the offset's steps scaled by ``offset_lr_scale``
    (Adam's steps do not depend on the gradient's scale, so its updates are scaled, not its
    gradient); the gradient clipped to ``max_grad_norm`` first when it is set."""
    transforms = [optax.adam(outer_lr_schedule(cfg))]
    if cfg.max_grad_norm > 0:
        transforms.insert(0, optax.clip_by_global_norm(cfg.max_grad_norm))
    if cfg.offset_lr_scale != 1.0:
        transforms.append(optax.masked(optax.scale(cfg.offset_lr_scale), _offset_only))
    return transforms[0] if len(transforms) == 1 else optax.chain(*transforms)


def _log_subset(batch: Transition, keep: int) -> Transition:
    return jax.tree_util.tree_map(lambda x: x[:, :keep], batch)


@dataclasses.dataclass(frozen=True)
class MetaTrainer:
    """Pure meta-training functions for one environment and config.

    ``init(key) -> MetaTrainState``;
    ``step(state, key, initial_policy=None) -> (state, metrics, TaskBatchLog)``: one whole
    meta-iteration (inner-batch rollouts, adaptation, outer rollouts, second-order outer gradient,
    Adam step); ``metrics["diagnostics"]`` holds :func:`mwcnp_jax.diagnostics.meta_diagnostics`
    (the offset's cosine with ``theta - initial_policy`` only when ``initial_policy`` is given);
    ``run(state, key, n_steps, initial_policy=None) -> (state, metrics [n], TaskBatchLog [n, ...])``:
    a ``lax.scan`` over ``step``. None of them is jitted: wrap the one you call in ``jax.jit``.

    With a ``mesh`` (:func:`mwcnp_jax.sharding.batch_mesh`) the task axis of every rollout batch
    is sharded over its devices.
    """

    env: Environment
    cfg: NormlConfig
    mesh: Mesh | None = None

    @property
    def nets(self) -> Networks:
        return make_networks(self.env, self.cfg)

    def init(self, key: jax.Array) -> MetaTrainState:
        params = init_meta_params(key, self.env, self.cfg)
        opt_state = make_optimizer(self.cfg).init(params)
        zero = jnp.zeros((), jnp.int32)
        return MetaTrainState(params, opt_state, zero, zero)

    def sample_task_ids(self, key: jax.Array) -> jax.Array:
        pool = self.env.train_task_ids
        replace = self.cfg.tasks_per_iteration > pool.shape[0]
        return jax.random.choice(key, pool, (self.cfg.tasks_per_iteration,), replace=replace)

    def step(self, state: MetaTrainState, key: jax.Array, initial_policy: dict | None = None):
        env, cfg, nets = self.env, self.cfg, self.nets
        task_key, inner_key, outer_key = jax.random.split(key, 3)
        # the minibatch split's own stream, so that the reference update draws what it always drew
        epoch_key = jax.random.fold_in(key, 3)
        task_ids = self.sample_task_ids(task_key)
        task_params = constrain(env.task_params(task_ids), self.mesh)
        params = state.params
        n = cfg.rollouts_per_task

        inner_batch = batched_real_rollouts(
            env, task_params, nets.act_fn, params.policy, inner_key, n, sampler=cfg.sampler
        )
        inner_batch = constrain(inner_batch, self.mesh)
        parts = jax.vmap(lambda b: inner_step(nets, cfg, params, b, env.horizon))(inner_batch)
        adapted = jax.vmap(apply_inner_step, in_axes=(None, 0))(params.policy, parts)
        outer_batch = batched_real_rollouts(
            env,
            task_params,
            nets.act_fn,
            constrain(adapted, self.mesh),
            outer_key,
            n,
            policy_per_task=True,
            sampler=cfg.sampler,
        )
        outer_batch = constrain(outer_batch, self.mesh)
        optimizer = make_optimizer(cfg)
        if cfg.clipped_surrogate:
            update = clipped_surrogate_update(
                nets, cfg, optimizer, state, inner_batch, outer_batch, adapted, epoch_key, env.horizon
            )
        else:
            update = policy_gradient_update(
                nets, cfg, optimizer, state, inner_batch, outer_batch, env.horizon
            )
        new_state = MetaTrainState(
            params=update.params,
            opt_state=update.opt_state,
            iteration=state.iteration + 1,
            skipped_updates=state.skipped_updates + update.skipped.astype(jnp.int32),
        )
        counts = physics_counts(env, inner_batch) + physics_counts(env, outer_batch)
        metrics = {
            # the mean per task of the mean return per kept episode
            "pre_update_return": jnp.mean(jax.vmap(mean_episode_return)(inner_batch)),
            "post_update_return": jnp.mean(jax.vmap(mean_episode_return)(outer_batch)),
            "outer_loss": update.loss,
            "grad_norm": update.grad_norm,
            "update_skipped": update.skipped,
            # int32 counts over both phases' rollouts, summed per chunk in the logs
            "diverged_steps": counts[0],
            "real_steps": counts[1],
            "diagnostics": {
                **meta_diagnostics(
                    params.policy,
                    params.inner_lr,
                    initial_policy,
                    parts,
                    adapted,
                    inner_batch,
                    outer_batch,
                    env.action_clip,
                ),
                **convergence_metrics(cfg, update.params.policy, initial_policy, state.iteration),
                **update.metrics,
            },
        }
        keep_n = cfg.logged_rollouts_per_phase
        both = jax.tree_util.tree_map(
            lambda a, b: jnp.concatenate([a, b], axis=1),
            _log_subset(inner_batch, keep_n),
            _log_subset(outer_batch, keep_n),
        )
        log = TaskBatchLog(both.obs, both.action, both.next_obs, both.mask, both.done & both.mask, task_ids)
        return new_state, metrics, log

    def run(self, state: MetaTrainState, key: jax.Array, n_steps: int, initial_policy: dict | None = None):
        def body(state, step_key):
            state, metrics, log = self.step(state, step_key, initial_policy)
            return state, (metrics, log)

        state, (metrics, log) = jax.lax.scan(body, state, jax.random.split(key, n_steps))
        return state, metrics, log
