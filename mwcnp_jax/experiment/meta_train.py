"""Stage 1, meta-training: one NoRML agent per seed, vmapped, every logged task batch handed to
a callback (the run folder's dataset writers).

    state, history = meta_train(env, norml_cfg, seeds=(0,), chunk_iterations=100)   # no files
    params, history = meta_train_stage(env, norml_cfg, out, seeds, 100, 10)         # a run folder
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mwcnp_jax.data import DatasetWriter
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.experiment.chunks import ChunkedStage, ProgressFn, check_skipped, chunk_summary
from mwcnp_jax.experiment.stages import Stage, dataset_dir, meta_train_chunks
from mwcnp_jax.experiment.state import fold_all, initial_meta_state, seed_keys, seed_map
from mwcnp_jax.memory import check_memory
from mwcnp_jax.norml import MetaTrainer, NormlConfig
from mwcnp_jax.progress import RunProgress
from mwcnp_jax.sharding import to_host

STAGE = Stage.META_TRAIN

LogFn = Callable[[int, object, np.ndarray], None]
"""``(seed index, logged TaskBatchLog [logged iterations, tasks, ...] on the host, their
meta-iteration numbers [logged iterations])``: called for each seed after each chunk that logged."""


def physics_backend(env: Environment) -> str | None:
    """The physics engine ``env`` steps with (the Walker's ``backend`` with "auto" resolved on
    this machine); None for an environment with a single engine."""
    return getattr(env, "resolved_backend", None)


def dataset_expectations(env: Environment, norml_cfg: NormlConfig) -> dict:
    """The metadata a run's dataset must have (keys as in ``meta.json``; ``env`` for the name)."""
    return {
        "env": env.name,
        "obs_dim": env.obs_dim,
        "act_dim": env.act_dim,
        "horizon": env.horizon,
        "rollouts_per_batch": norml_cfg.logged_rollouts_per_batch,
        "log_every_iterations": norml_cfg.log_every_iterations,
        "storage_dtype": norml_cfg.log_dtype,
    }


def diagnostics_rows(
    metrics: dict, seeds: tuple[int, ...], first_iteration: int, every: int, last_iteration: int
) -> list[dict]:
    """One chunk's per-iteration host metrics (leaves ``[seeds, iterations]``, the diagnostics
    flattened in) -> a row ``{iteration, seed, ...}`` for every seed at every iteration that is a
    multiple of ``every`` or is ``last_iteration``."""
    n_iterations = np.shape(metrics["pre_update_return"])[1]
    rows = []
    for offset in range(n_iterations):
        iteration = first_iteration + offset
        if iteration % every and iteration != last_iteration:
            continue
        for i, seed in enumerate(seeds):
            row: dict[str, int | float | bool] = {"iteration": iteration, "seed": seed}
            for name, values in metrics.items():
                value = np.asarray(values)[i, offset]
                row[name] = bool(value) if value.dtype == bool else float(value)
            rows.append(row)
    return rows


class MetaTraining(ChunkedStage):
    """Meta-training of ``seeds`` under ``norml_cfg`` in chunks of ``chunk_iterations``
    meta-iterations (a :class:`~mwcnp_jax.experiment.chunks.ChunkedStage`): ``initial`` holds
    the states before training (leaves ``[seeds, ...]``); each chunk's rows are its summary and
    :func:`diagnostics_rows`; ``log_fn`` receives the logged task batches."""

    stage = STAGE

    def __init__(
        self,
        env: Environment,
        norml_cfg: NormlConfig,
        seeds: tuple[int, ...],
        chunk_iterations: int,
        diagnostics_every: int = 10,
        mesh=None,
        log_fn: LogFn | None = None,
    ):
        self.env, self.norml_cfg, self.seeds, self.log_fn = env, norml_cfg, seeds, log_fn
        self.units_per_chunk, self.diagnostics_every = chunk_iterations, diagnostics_every
        trainer = MetaTrainer(env, norml_cfg, mesh)
        self.root_keys = seed_keys(seeds, STAGE)
        self.n_chunks = meta_train_chunks(norml_cfg.n_iterations, chunk_iterations)
        self.initial = initial_meta_state(trainer, seeds)
        # every divides chunk_iterations or is a multiple of it
        stride = self.stride = min(norml_cfg.log_every_iterations, chunk_iterations)

        def run_and_subsample(state, key, initial_policy):
            state, metrics, batch_log = trainer.run(state, key, chunk_iterations, initial_policy)
            return state, metrics, jax.tree_util.tree_map(lambda x: x[stride - 1 :: stride], batch_log)

        self.run_chunk = jax.jit(seed_map(run_and_subsample, len(seeds)))

    def before(self, state, done_chunks: int, history: list[dict]) -> None:
        """Refuse (``MemoryBudgetError``) a chunk that cannot fit the device's free memory."""
        cfg = self.norml_cfg
        check_memory(
            self.run_chunk,
            (state, fold_all(self.root_keys, done_chunks + 1), self.initial.params.policy),
            f"a meta-train chunk ({self.units_per_chunk} iterations x {cfg.tasks_per_iteration} tasks x "
            f"{cfg.rollouts_per_task} rollouts x {len(self.seeds)} seeds)",
            "lower norml.tasks_per_iteration, norml.rollouts_per_task, --seeds or --meta-chunk-iterations",
        )

    def postfix(self, row: dict) -> dict:
        return {"post": f"{row['post_update_return']:.2f}"}

    def step(self, state, chunk: int):
        chunk_iterations, every = self.units_per_chunk, self.norml_cfg.log_every_iterations
        keys = fold_all(self.root_keys, chunk + 1)
        state, metrics, batch_log = self.run_chunk(state, keys, self.initial.params.policy)
        # log leaves [seeds, chunk_iterations // stride, tasks, ...]
        metrics, batch_log, host_state = to_host((metrics, batch_log, state))
        check_skipped(STAGE.label, metrics, chunk)
        iterations = chunk * chunk_iterations + np.arange(self.stride - 1, chunk_iterations, self.stride)
        logged = (iterations + 1) % every == 0
        if logged.any() and self.log_fn is not None:
            for i in range(len(self.seeds)):
                seed_log = jax.tree_util.tree_map(lambda x, i=i: x[i][logged], batch_log)
                self.log_fn(i, seed_log, iterations[logged])
        diagnostics = metrics.pop("diagnostics")
        rows = diagnostics_rows(
            {**metrics, **diagnostics},
            self.seeds,
            chunk * chunk_iterations,
            self.diagnostics_every,
            self.norml_cfg.n_iterations - 1,
        )
        summary = {**chunk_summary(metrics, chunk), "physics_backend": physics_backend(self.env)}
        return state, host_state, [summary, *rows]


def meta_train(
    env: Environment,
    norml_cfg: NormlConfig,
    seeds: tuple[int, ...] = (0,),
    chunk_iterations: int = 100,
    diagnostics_every: int = 10,
    mesh=None,
    *,
    log_fn: LogFn | None = None,
    progress_fn: ProgressFn | None = None,
):
    """Meta-train one NoRML agent per seed, without files -> ``(MetaTrainState [seeds], history)``
    (the history as :func:`meta_train_stage`'s). ``norml_cfg.n_iterations`` must be a multiple of
    ``chunk_iterations``; ``log_fn`` receives every logged task batch."""
    training = MetaTraining(env, norml_cfg, seeds, chunk_iterations, diagnostics_every, mesh, log_fn)
    return training.run(progress_fn=progress_fn)


def append_log(
    writer: DatasetWriter, descriptor_table: np.ndarray, batch_log, iterations: np.ndarray
) -> None:
    """One chunk's logged TaskBatchLog ``[logged iterations, tasks, ...]`` -> one dataset shard;
    ``iterations [logged iterations]`` are their meta-iteration numbers, ``descriptor_table
    [n_tasks]`` is ``env.describe_tasks`` of every task id."""
    n_tasks = batch_log.task_id.shape[1]
    flat = lambda x: x.reshape(-1, *x.shape[2:])
    task_ids = flat(batch_log.task_id).astype(np.int32)
    writer.append(
        obs=flat(batch_log.obs),
        action=flat(batch_log.action),
        next_obs=flat(batch_log.next_obs),
        mask=flat(batch_log.mask),
        done=flat(batch_log.done),
        task_id=task_ids,
        iteration=np.repeat(iterations, n_tasks).astype(np.int32),
        task_descriptor=descriptor_table[task_ids],
    )


def meta_train_stage(
    env: Environment,
    norml_cfg: NormlConfig,
    out: Path,
    seeds: tuple[int, ...],
    chunk_iterations: int,
    diagnostics_every: int,
    mesh=None,
    progress: RunProgress | None = None,
    identity: dict | None = None,
):
    """Meta-train one NoRML agent per seed in run folder ``out``, logging every task batch to its
    dataset (:func:`mwcnp_jax.experiment.stages.dataset_dir`) and resuming from the stage's
    checkpoint -> ``(meta params with a leading [seeds] axis, history)``.

    ``identity`` (:func:`mwcnp_jax.experiment.record.run_identity`), where given, is recorded as
    ``"run"`` in the checkpoint's metadata and in each new dataset's ``meta.json``.

    The history (the stage's log) holds a summary row per chunk (``{chunk, ...}``) and the
    per-iteration metrics and diagnostics (:mod:`mwcnp_jax.diagnostics`) of every seed every
    ``diagnostics_every`` iterations (``{iteration, seed, ...}``).
    """
    training = MetaTraining(env, norml_cfg, seeds, chunk_iterations, diagnostics_every, mesh)
    checkpoint = training.checkpoint(out, identity)
    state, done_chunks, history = checkpoint.resume(training.initial, STAGE.label)
    writers = [
        DatasetWriter(
            dataset_dir(out, seeds, i),
            env_name=env.name,
            obs_dim=env.obs_dim,
            act_dim=env.act_dim,
            horizon=env.horizon,
            rollouts_per_batch=norml_cfg.logged_rollouts_per_batch,
            seed=seed,
            log_every_iterations=norml_cfg.log_every_iterations,
            storage_dtype=norml_cfg.log_dtype,
            extra_meta=None if identity is None else {"run": identity},
        )
        for i, seed in enumerate(seeds)
    ]
    if done_chunks == training.n_chunks and all(w.meta.get("complete") for w in writers):
        return state.params, history
    for writer in writers:
        writer.truncate(done_chunks * chunk_iterations)
    table = np.asarray(env.describe_tasks(env.task_params(jnp.arange(env.n_tasks))), np.float32)
    training.log_fn = lambda i, batch_log, iterations: append_log(writers[i], table, batch_log, iterations)
    state, history = training.run_saved(checkpoint, (state, done_chunks, history), progress)
    for writer in writers:
        writer.finish()
    return state.params, history
