"""Test-time adaptation of the meta-policy by every method of :mod:`mwcnp_jax.methods`, and
its evaluation in the real target tasks: for one target task and one seed, every method starts
from the same real data and is scored with the same evaluation noise.
"""

from __future__ import annotations

import dataclasses
import operator
from typing import ClassVar, Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp

from mwcnp_jax import methods
from mwcnp_jax.cnp import CNP, CNPModel, ContextBatch, clip_to_support
from mwcnp_jax.envs.base import Environment, PyTree
from mwcnp_jax.methods import AdaptationData
from mwcnp_jax.norml import MetaParams, NormlConfig, apply_inner_step, inner_step, make_networks
from mwcnp_jax.ranges import check_ranges
from mwcnp_jax.rollout import (
    SAMPLERS,
    Transition,
    episode_return,
    first_episode,
    imagined_rollout,
    mean_episode_length,
    physics_counts,
    real_rollout,
    stack_trees,
)
from mwcnp_jax.sharding import Mesh, constrain

ImaginationLength = Literal["horizon", "context"]
IMAGINATION_LENGTHS = get_args(ImaginationLength)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """The test protocol."""

    n_adaptation_rollouts: int = 25
    """Rollouts of one inner step: ORACLE's real ones; MWCNP's 1 real + the rest imagined."""
    n_eval_rollouts: int = 25
    """Real rollouts that score each adapted policy."""
    n_seeds: int = 5
    """Evaluation seeds per target task (each adapts from its own real rollout)."""
    n_kept_imagined: int = 3
    """Imagined rollouts kept per (task, seed) for the figures."""
    imagination_noise: float = 1.0
    """Scale of the CNP's predicted std in imagined steps: 1 samples it (the paper), 0 follows the mean."""
    imagination_length: ImaginationLength = "horizon"
    """How long an imagined rollout may run: "horizon" (until it is predicted to end, at most the
    environment's horizon; the default) or "context" (no longer than the real data the setting
    reads: 5 or 50 steps in the cart-pole settings, the paper's "roll-out lengths of 5 and 50"
    read literally; the whole horizon where a setting reads the whole real rollout)."""
    tasks_per_batch: int = 25
    """The most target tasks evaluated per compiled call (the progress bar advances per batch);
    0: all target tasks in one call. Fewer are taken where that many would not fit the device's
    free memory, or run out of it (``mwcnp_jax.experiment.evaluate.evaluate``). With ``threefry2x32`` keys
    (the experiments' default) a task's draws do not depend on the batch; with ``rbg`` they do, so an ``rbg`` result is reproduced
    with the same value (earlier runs evaluated all target tasks in one call: 0)."""

    imagination_clip: float = 0.0
    """Imagined observations are clipped to the dataset's
    ``obs_mean +- imagination_clip * obs_std`` (the CNP's normaliser), keeping imagined states
    within the data's support; 0: not clipped (the paper)."""

    RANGES: ClassVar[dict[str, str]] = {
        "n_adaptation_rollouts": "[2, inf)",  # 1 real + at least one imagined
        "n_eval_rollouts": "(0, inf)",
        "n_seeds": "(0, inf)",
        "n_kept_imagined": "[0, inf)",
        "imagination_noise": "[0, inf)",
        "tasks_per_batch": "[0, inf)",
        "imagination_clip": "[0, inf)",
    }

    def __post_init__(self):
        check_ranges(self, self.RANGES, "eval")
        if self.imagination_length not in IMAGINATION_LENGTHS:
            raise ValueError(
                f"eval.imagination_length must be one of {', '.join(IMAGINATION_LENGTHS)}, "
                f"got {self.imagination_length!r}"
            )


class TaskEvaluation(NamedTuple):
    """Results for one (task, seed); batched ones carry leading ``[tasks, seeds]`` axes. The
    three rollout fields are ``None`` in :meth:`without_rollouts`."""

    returns: dict  # method -> [] mean undiscounted return over the evaluation rollouts
    real: Transition | None  # [T] the real rollout the adaptation saw (mask cut to the context)
    imagined: Transition | None  # [n_kept_imagined, T]
    evaluated: dict | None  # method -> Transition [T], the first evaluation rollout
    episode_length: dict  # "real" / "imagined" -> [] mean length under the meta-policy
    physics: dict  # "adaptation" / each method -> [2] int32 (diverged steps, steps) of its real rollouts

    def without_rollouts(self) -> TaskEvaluation:
        """The returns, episode lengths and physics counts alone (rollouts ``None``)."""
        return self._replace(real=None, imagined=None, evaluated=None)


class Adaptation(NamedTuple):
    """What :meth:`Evaluator.adapt` made for one (task, seed)."""

    policies: dict  # method name -> policy params, for every method of mwcnp_jax.methods.METHODS
    real: Transition  # [T] the real rollout the adaptation saw (mask cut to the context)
    imagined: Transition  # [n_kept_imagined, T]
    lengths: dict  # "real" / "imagined" -> [] mean episode length under the meta-policy
    counts: jax.Array  # [2] int32 diverged steps and steps of the real adaptation rollouts


def first_transitions(rollout: Transition, n: int | jax.Array | None) -> Transition:
    """Keep only the first ``n`` transitions valid (``None`` keeps the whole rollout; ``n`` may
    be traced, so one compiled evaluation serves every context size)."""
    if n is None:
        return rollout
    return rollout._replace(mask=rollout.mask & (jnp.arange(rollout.mask.shape[-1]) < n))


def as_context(rollouts: Transition) -> ContextBatch:
    """Flatten rollouts ``[..., T]`` into one CNP context set ``[N]``."""
    flat = lambda x, d: x.reshape(-1, *x.shape[x.ndim - d :]) if d else x.reshape(-1)
    return ContextBatch(
        flat(rollouts.obs, 1), flat(rollouts.action, 1), flat(rollouts.next_obs, 1), flat(rollouts.mask, 0)
    )


@dataclasses.dataclass(frozen=True)
class Evaluator:
    """Test-time adaptation and evaluation for one environment and config; pure, not jitted.

    Holds static settings only. Every method takes ``n_context``: NORML-1 and MWCNP read only the
    first ``n_context`` transitions of the real rollout (``None``: the whole rollout; it may be
    traced, so one compiled evaluation serves every setting). With a ``mesh`` the task axis of
    :meth:`evaluate_tasks` is sharded over its devices.
    """

    env: Environment
    norml_cfg: NormlConfig
    cnp: CNP
    eval_cfg: EvalConfig
    mesh: Mesh | None = None

    def adaptation_rollouts(
        self,
        meta_params: MetaParams,
        cnp_model: CNPModel,
        task_params: PyTree,
        key: jax.Array,
        n_context: int | jax.Array | None = None,
    ):
        """The meta-policy's adaptation data in one task -> ``(real, one_real, imagined, latent)``.

        ``real [n, T]``: ``n = n_adaptation_rollouts`` real rollouts, sampled as in meta-training
        (``norml.sampler``); ``one_real [1, T]``: the first episode of the first, its mask cut to
        the context; ``latent``: the CNP's task latent from ``one_real``; ``imagined [n - 1, T]``:
        rollouts imagined in the CNP from the real initial observation (their masks cut to the
        context too with ``eval.imagination_length == "context"``).
        """
        env, cnp = self.env, self.cnp
        act = make_networks(env, self.norml_cfg).act_fn(meta_params.policy)
        real_key, imagine_key = jax.random.split(key)
        n = self.eval_cfg.n_adaptation_rollouts
        rollout = SAMPLERS[self.norml_cfg.sampler]
        real = jax.vmap(lambda k: rollout(env, task_params, act, k))(jax.random.split(real_key, n))
        one_real = first_transitions(first_episode(jax.tree_util.tree_map(lambda x: x[:1], real)), n_context)
        latent = cnp.latent(cnp_model, as_context(one_real))

        def sample(k, obs, action):
            next_obs, done = cnp.sample_transition(
                cnp_model, latent, k, obs, action, self.eval_cfg.imagination_noise
            )
            return clip_to_support(cnp_model, next_obs, self.eval_cfg.imagination_clip), done

        initial_obs = one_real.obs[0, 0]
        imagined = jax.vmap(lambda k: imagined_rollout(env, sample, act, k, initial_obs))(
            jax.random.split(imagine_key, n - 1)
        )
        if self.eval_cfg.imagination_length == "context":
            imagined = first_transitions(imagined, n_context)
        return real, one_real, imagined, latent

    def adapt(
        self,
        meta_params: MetaParams,
        cnp_model: CNPModel,
        task_params: PyTree,
        key: jax.Array,
        n_context: int | jax.Array | None = None,
    ) -> Adaptation:
        """Adapt to one task by every method of :data:`mwcnp_jax.methods.METHODS`.

        The stepping methods' batches (each padded to ``n_adaptation_rollouts`` rollouts) share
        one traced inner step; the others are built from ``theta`` and those steps.
        """
        env, norml_cfg = self.env, self.norml_cfg
        nets = make_networks(env, norml_cfg)
        real, one_real, imagined, _ = self.adaptation_rollouts(
            meta_params, cnp_model, task_params, key, n_context
        )
        data = AdaptationData(real, one_real, imagined)
        stepping = {m.name: m.batch for m in methods.METHODS if m.batch is not None}
        batches = stack_trees([batch(data) for batch in stepping.values()])
        parts = jax.vmap(lambda b: inner_step(nets, norml_cfg, meta_params, b, env.horizon))(batches)
        steps = {
            name: jax.tree_util.tree_map(operator.itemgetter(i), parts) for i, name in enumerate(stepping)
        }
        theta = meta_params.policy
        policies = {
            m.name: m.policy(theta, steps) if m.policy is not None else apply_inner_step(theta, steps[m.name])
            for m in methods.METHODS
        }
        keep = jax.tree_util.tree_map(lambda x: x[: self.eval_cfg.n_kept_imagined], imagined)
        lengths = {"real": mean_episode_length(real), "imagined": mean_episode_length(imagined)}
        return Adaptation(
            policies,
            jax.tree_util.tree_map(lambda x: x[0], one_real),
            keep,
            lengths,
            physics_counts(env, real),
        )

    def evaluate_task(
        self,
        meta_params: MetaParams,
        cnp_model: CNPModel,
        task_params: PyTree,
        key: jax.Array,
        n_context: int | jax.Array | None = None,
    ) -> TaskEvaluation:
        """Adapt by every method and score each with the same evaluation keys (one task, one seed)."""
        adapt_key, eval_key = jax.random.split(key)
        adaptation = self.adapt(meta_params, cnp_model, task_params, adapt_key, n_context)
        nets = make_networks(self.env, self.norml_cfg)
        eval_keys = jax.random.split(eval_key, self.eval_cfg.n_eval_rollouts)

        def score(policy):
            act = nets.act_fn(policy)
            rollouts = jax.vmap(lambda k: real_rollout(self.env, task_params, act, k))(eval_keys)
            first = jax.tree_util.tree_map(lambda x: x[0], rollouts)
            return jnp.mean(episode_return(rollouts)), first, physics_counts(self.env, rollouts)

        names = list(adaptation.policies)
        scored = jax.vmap(score)(stack_trees([adaptation.policies[m] for m in names]))  # one traced rollout
        returns, evaluated, counts = (
            {m: jax.tree_util.tree_map(operator.itemgetter(i), part) for i, m in enumerate(names)}
            for part in scored
        )
        physics = {"adaptation": adaptation.counts, **counts}
        return TaskEvaluation(
            returns, adaptation.real, adaptation.imagined, evaluated, adaptation.lengths, physics
        )

    def evaluate_tasks(
        self,
        meta_params: MetaParams,
        cnp_model: CNPModel,
        task_params: PyTree,
        key: jax.Array,
        n_context: int | jax.Array | None = None,
        first_task: int | jax.Array = 0,
    ) -> TaskEvaluation:
        """:meth:`evaluate_task` over ``task_params [tasks]`` and ``eval_cfg.n_seeds`` seeds.

        Seed ``j`` of task ``i`` uses ``fold_in(fold_in(key, first_task + i), j)``: a batch of
        target tasks starting at ``first_task`` draws what the whole list would draw for them.
        Leaves ``[tasks, seeds, ...]``.
        """
        n_tasks = jax.tree_util.tree_leaves(task_params)[0].shape[0]
        task_params = constrain(task_params, self.mesh)

        def one(task_index, seed, params):
            k = jax.random.fold_in(jax.random.fold_in(key, task_index), seed)
            return self.evaluate_task(meta_params, cnp_model, params, k, n_context)

        seeds = jnp.arange(self.eval_cfg.n_seeds)
        per_seed = lambda i, params: jax.vmap(lambda s: one(i, s, params))(seeds)
        return constrain(jax.vmap(per_seed)(first_task + jnp.arange(n_tasks), task_params), self.mesh)
