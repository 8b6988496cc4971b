"""Stage 3, the evaluation: adapt and evaluate every method on the target tasks, for every test
setting and training seed, in batches of target tasks that fit the device, each batch stored
where a store is given.

    result = evaluate(env, norml_cfg, cnp_cfg, eval_cfg, meta_params, cnp_model, settings, seeds)
    result.evaluations["all"].returns                    # {method: [seeds, tasks, eval_seeds]}
"""

from __future__ import annotations

import functools
import logging
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from mwcnp_jax import provenance
from mwcnp_jax.adapt import EvalConfig, Evaluator, TaskEvaluation
from mwcnp_jax.cnp import CNP, CNPConfig
from mwcnp_jax.config import Setting
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.errors import ConfigError
from mwcnp_jax.experiment.batch_sizing import fitting_batch_size, smaller_batch_size, task_batches
from mwcnp_jax.experiment.stages import Stage
from mwcnp_jax.experiment.state import seed_keys, seed_map
from mwcnp_jax.experiment.status import RunStatus
from mwcnp_jax.experiment.store import EvaluationStore, models_digest, padded_template
from mwcnp_jax.memory import is_out_of_memory
from mwcnp_jax.norml import NormlConfig
from mwcnp_jax.sharding import to_host

log = logging.getLogger("mwcnp_jax")


class Evaluation(NamedTuple):
    """What :func:`evaluate` returns: ``status`` (``FINISHED``, or ``SHARE_STORED`` where other
    shares' batches are missing), ``evaluations`` ``{setting: TaskEvaluation}`` with leaves
    ``[seeds, tasks, eval_seeds, ...]`` (empty unless ``FINISHED``) and ``message`` (why it
    stopped; empty when ``FINISHED``)."""

    status: RunStatus
    evaluations: dict[str, TaskEvaluation]
    message: str = ""


def batch_evaluator(
    env: Environment,
    norml_cfg: NormlConfig,
    cnp_cfg: CNPConfig,
    eval_cfg: EvalConfig,
    n_seeds: int,
    mesh=None,
    keep_rollouts: bool = True,
):
    """The jitted evaluation of one batch of target tasks for ``n_seeds`` training seeds:
    ``(meta params [seeds], CNP models [seeds], keys [seeds], n_context, task_ids [tasks],
    first_task) -> TaskEvaluation`` with leaves ``[seeds, tasks, eval_seeds, ...]`` (rollouts
    ``None`` without ``keep_rollouts``). One compile serves every setting (``n_context`` is traced)
    and every batch of one size; ``first_task`` offsets the per-task keys."""
    evaluator = Evaluator(env, norml_cfg, CNP(env.obs_dim, env.act_dim, cnp_cfg), eval_cfg, mesh)

    @jax.jit
    def evaluate(meta_params, cnp_model, keys, n_context, task_ids, first_task):
        targets = env.task_params(task_ids)
        one_seed = lambda m, c, k: evaluator.evaluate_tasks(m, c, targets, k, n_context, first_task)
        result = seed_map(one_seed, n_seeds)(meta_params, cnp_model, keys)
        return result if keep_rollouts else result.without_rollouts()

    return evaluate


def batch_output_shapes(evaluate, meta_params, cnp_model, keys: jax.Array, size: int):
    """The output shapes of :func:`batch_evaluator`'s ``evaluate`` for batches of ``size`` target
    tasks (every setting's: the context size is traced), from ``jax.eval_shape``: nothing runs."""
    return jax.eval_shape(evaluate, meta_params, cnp_model, keys, 0, jnp.zeros(size, jnp.int32), 0)


def evaluate(
    env: Environment,
    norml_cfg: NormlConfig,
    cnp_cfg: CNPConfig,
    eval_cfg: EvalConfig,
    meta_params,
    cnp_model,
    settings: tuple[Setting, ...],
    seeds: tuple[int, ...],
    mesh=None,
    keep_rollouts: bool = True,
    store: EvaluationStore | None = None,
    share: tuple[int, int] = (0, 1),
) -> Evaluation:
    """Adapt and evaluate on the target tasks for every setting and seed, in batches of at most
    ``eval_cfg.tasks_per_batch`` target tasks: fewer where a batch of that size would not fit
    the device's free memory (:func:`~mwcnp_jax.experiment.batch_sizing.fitting_batch_size`),
    and fewer again when a batch runs out of device memory (XLA's ``RESOURCE_EXHAUSTED``,
    :func:`~mwcnp_jax.experiment.batch_sizing.smaller_batch_size`): the stage starts over at the
    smaller size, loading the stored batches whose tasks and size it plans again, computing the
    others. Without ``keep_rollouts`` the rollouts (``real``, ``imagined``, ``evaluated``) are
    ``None``, and only the returns, episode lengths and physics counts leave the device.

    With ``store`` every finished batch is saved there under a key naming what computed it
    (:meth:`EvaluationStore.key`: the store's identity, the batch and a digest of the trained
    models). Run again, the stage loads each batch whose key matches and computes the others, so
    an interrupted evaluation loses one batch at most.

    ``share = (K, N)`` computes only the batches whose index (settings x batches, in order) is K
    modulo N (a store is needed, ``ConfigError`` without); where another share's batch is not
    stored, the result's status is ``SHARE_STORED`` once this share's are.
    """
    if share[1] > 1 and store is None:
        raise ConfigError("an evaluation split into shares needs a store for its batches")
    n_tasks, multiple = len(env.target_task_ids), 1 if mesh is None else mesh.size
    keys = seed_keys(seeds, Stage.EVALUATE)
    evaluate_batch = batch_evaluator(env, norml_cfg, cnp_cfg, eval_cfg, len(seeds), mesh, keep_rollouts)
    models = (meta_params, cnp_model, keys)
    per_batch = fitting_batch_size(evaluate_batch, models, n_tasks, eval_cfg.tasks_per_batch, multiple)
    while True:
        log.info("evaluation: %d of %d target tasks per call", task_batches(n_tasks, per_batch)[0], n_tasks)
        try:
            return _evaluate_in_batches(env, evaluate_batch, per_batch, models, settings, mesh, store, share)
        except jax.errors.JaxRuntimeError as err:
            smaller = smaller_batch_size(n_tasks, per_batch)
            if not is_out_of_memory(err) or smaller is None:
                raise
            log.warning(
                "evaluation ran out of device memory at %d tasks per call; %d next", per_batch, smaller
            )
            per_batch = smaller


def _computed_batch(evaluate_batch, args: tuple, n_kept: int):
    """``evaluate_batch(*args)`` on the host, cut to its first ``n_kept`` tasks (the rest pad the
    batch) -> ``(part, seconds)`` (its compile included unless ``fitting_batch_size`` compiled it
    before)."""
    start = time.perf_counter()
    part = jax.tree_util.tree_map(lambda x: x[:, :n_kept], to_host(evaluate_batch(*args)))
    return part, round(time.perf_counter() - start, 3)


def _template(output_shapes, n_kept: int):
    return padded_template(output_shapes(), n_kept)


def _evaluate_in_batches(
    env: Environment,
    evaluate_batch,
    per_batch: int,
    models: tuple,
    settings: tuple[Setting, ...],
    mesh,
    store: EvaluationStore | None,
    share: tuple[int, int],
) -> Evaluation:
    """:func:`evaluate` in batches of ``per_batch`` target tasks (0: all) with the jitted
    ``evaluate_batch`` of :func:`batch_evaluator`; ``models``: its first three arguments."""
    target_ids = np.asarray(env.target_task_ids)
    size, batches = task_batches(len(target_ids), per_batch, 1 if mesh is None else mesh.size)
    meta_params, cnp_model, keys = models
    output_shapes = functools.cache(
        lambda: batch_output_shapes(evaluate_batch, meta_params, cnp_model, keys, size)
    )
    part_of, n_shares = share
    digest = models_digest(meta_params, cnp_model) if store is not None else None
    computed_by = provenance.computed_by() if store is not None else {}
    # Every (setting, batch), with its stored part where one was saved for this identity: the
    # bar starts at the loaded count, so its rate and time left count computed batches only.
    plan = []
    for setting in settings:
        n = env.horizon if setting.n_context_transitions is None else setting.n_context_transitions
        for batch in batches:
            key, stored = None, None
            if store is not None:
                key = store.key(setting.name, batch, target_ids[batch], size, digest)
                stored = store.get(key, functools.partial(_template, output_shapes, batch.size))
            plan.append((setting, n, batch, key, stored))
    n_loaded = sum(stored is not None for *_, stored in plan)
    other_shares = {i for i, (*_, stored) in enumerate(plan) if stored is None and i % n_shares != part_of}
    parts: dict[str, list] = {setting.name: [] for setting in settings}
    total, label, unit = len(plan) - len(other_shares), Stage.EVALUATE.label, Stage.EVALUATE.unit
    with tqdm(total=total, initial=n_loaded, desc=label, unit=unit, dynamic_ncols=True) as bar:
        for i, (setting, n, batch, key, stored) in enumerate(plan):
            if i in other_shares:
                continue
            if stored is None:
                bar.set_postfix_str(f"{setting.name}, tasks {batch[0]}-{batch[-1]}")
                padded = np.resize(target_ids[batch], size)  # repeats, dropped below
                args = (*models, n, jnp.asarray(padded), int(batch[0]))
                stored, seconds = _computed_batch(evaluate_batch, args, batch.size)
                if store is not None and key is not None:
                    store.put(key, stored, {**computed_by, "seconds": seconds})
                bar.update()
            parts[setting.name].append(stored)
    if other_shares and store is not None:
        folder = store.folder
        message = (
            f"share {part_of} of {n_shares} of the evaluation is stored in {folder}; {len(other_shares)} of "
            f"the {len(plan)} batches belong to other shares: copy their *.ckpt into {folder} and "
            "run again without --eval-share to finish"
        )
        return Evaluation(RunStatus.SHARE_STORED, {}, message)
    results = {
        name: jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *setting_parts)
        for name, setting_parts in parts.items()
    }
    if n_loaded and store is not None:
        log.info("evaluation: %d of %d batches loaded from %s", n_loaded, len(plan), store.folder)
    return Evaluation(RunStatus.FINISHED, results)
