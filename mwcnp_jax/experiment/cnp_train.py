"""Stage 2, CNP training: one CNP per seed, offline, from the dataset meta-training logged.

model, history = train_cnp(env, cnp_cfg, data, seeds=(0,))        # data: cnp_data(...) of each seed
model, history = cnp_stage(env, norml_cfg, cnp_cfg, out, seeds)   # a run folder's datasets
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer, fit_normalizer, to_device_dataset
from mwcnp_jax.data import load_dataset
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.experiment.chunks import (
    ChunkCheckpoint,
    OnChunk,
    ProgressFn,
    check_skipped,
    chunk_summary,
    progress_lines,
    run_chunks,
)
from mwcnp_jax.experiment.meta_train import dataset_expectations
from mwcnp_jax.experiment.stages import Stage, cnp_chunks, dataset_dir
from mwcnp_jax.experiment.state import fold_all, initial_cnp_state, seed_keys, seed_map
from mwcnp_jax.memory import check_memory
from mwcnp_jax.norml import NormlConfig
from mwcnp_jax.progress import RunProgress
from mwcnp_jax.rollout import stack_trees
from mwcnp_jax.sharding import to_host

STAGE = Stage.CNP_TRAIN


def cnp_data(env: Environment, norml_cfg: NormlConfig, cnp_cfg: CNPConfig, root: Path):
    """A dataset folder, refused unless logged as ``norml_cfg`` says
    -> (normaliser, training DeviceDataset, validation DeviceDataset)."""
    expected = dataset_expectations(env, norml_cfg)
    dataset = load_dataset(root, env_name=expected.pop("env"), **expected)
    train_set, val_set = dataset.split(cnp_cfg.validation_fraction)
    normalizer = fit_normalizer(train_set.obs, train_set.action, train_set.next_obs, train_set.mask)
    device = lambda d: to_device_dataset(d.obs, d.action, d.next_obs, d.mask, d.done)
    return normalizer, device(train_set), device(val_set)


class CNPTraining:
    """CNP training of ``seeds`` under ``cnp_cfg`` from ``data = (normalizers, training sets,
    validation sets)``, each stacked over ``[seeds]`` (:func:`cnp_data` per seed, stacked):
    :attr:`initial`, :attr:`n_chunks` and :meth:`step`, the chunk loop's step."""

    def __init__(self, env: Environment, cnp_cfg: CNPConfig, data: tuple, seeds: tuple[int, ...], mesh=None):
        normalizers, self.train_data, self.val_data = data
        self.cnp_cfg, n_seeds = cnp_cfg, len(seeds)
        trainer = CNPTrainer(CNP(env.obs_dim, env.act_dim, cnp_cfg), mesh)
        self.root_keys = seed_keys(seeds, STAGE)
        self.n_chunks = cnp_chunks(cnp_cfg)
        self.initial = initial_cnp_state(trainer, seeds, normalizers)
        self.run = jax.jit(seed_map(lambda s, k, d: trainer.run(s, k, d, cnp_cfg.steps_per_chunk), n_seeds))
        self.validate = jax.jit(seed_map(trainer.validation_losses, n_seeds))
        self.val_keys = fold_all(self.root_keys, 10**6)
        self.n_seeds = n_seeds

    def check_memory(self, state, done_chunks: int) -> None:
        """Refuse (``MemoryBudgetError``) a chunk that cannot fit the device's free memory."""
        cfg = self.cnp_cfg
        check_memory(
            self.run,
            (state, fold_all(self.root_keys, done_chunks + 1), self.train_data),
            f"a CNP chunk ({cfg.steps_per_chunk} steps x {cfg.batch_tasks} task batches x "
            f"{self.n_seeds} seeds, with the dataset on the device)",
            "lower cnp.batch_tasks, cnp.steps_per_chunk or --seeds",
        )

    def validation_row(self, model) -> dict:
        """The validation losses of ``model [seeds]``, means over the seeds."""
        nll, bce = to_host(self.validate(model, self.val_keys, self.val_data))
        return {"validation_nll": float(np.mean(nll)), "validation_termination_bce": float(np.mean(bce))}

    def step(self, state, chunk: int):
        """The chunk loop's step: the row is the chunk's summary, its step and validation losses."""
        state, metrics = self.run(state, fold_all(self.root_keys, chunk + 1), self.train_data)
        metrics, host_state = to_host((metrics, state))
        check_skipped(STAGE.label, metrics, chunk)
        row = chunk_summary(metrics, chunk)
        row.update(step=int(np.max(host_state.step)), **self.validation_row(state.model))
        return state, host_state, [row]

    def run_chunks(
        self,
        state,
        done_chunks: int = 0,
        history: list[dict] | None = None,
        on_chunk: OnChunk | None = None,
        progress_fn: ProgressFn | None = None,
    ):
        """The chunks after ``done_chunks`` from ``state`` -> ``(state, history)``; a new history
        starts with the validation losses before training (``{"step": 0, ...}``)."""
        history = [] if history is None else history
        if done_chunks < self.n_chunks:
            self.check_memory(state, done_chunks)
        if not history:
            history.append({"step": 0, **self.validation_row(state.model)})
        return run_chunks(
            self.step,
            state,
            range(done_chunks, self.n_chunks),
            label=STAGE.label,
            unit=STAGE.unit,
            units_per_chunk=self.cnp_cfg.steps_per_chunk,
            history=history,
            postfix=lambda row: {"val_nll": f"{row['validation_nll']:.3f}"},
            on_chunk=on_chunk,
            progress_fn=progress_fn,
        )


def train_cnp(
    env: Environment,
    cnp_cfg: CNPConfig,
    data: tuple,
    seeds: tuple[int, ...] = (0,),
    mesh=None,
    *,
    progress_fn: ProgressFn | None = None,
):
    """Train one CNP per seed from ``data`` (as :class:`CNPTraining`), without files
    -> ``(CNPTrainState [seeds], history)``."""
    training = CNPTraining(env, cnp_cfg, data, seeds, mesh)
    return training.run_chunks(training.initial, progress_fn=progress_fn)


def cnp_stage(
    env: Environment,
    norml_cfg: NormlConfig,
    cnp_cfg: CNPConfig,
    out: Path,
    seeds: tuple[int, ...],
    mesh=None,
    progress: RunProgress | None = None,
    identity: dict | None = None,
):
    """Train one CNP per seed offline from that seed's dataset in run folder ``out`` (logged as
    ``norml_cfg`` says), resuming from the stage's checkpoint -> CNP models ``[seeds]`` and the
    history; ``identity`` as in :func:`mwcnp_jax.experiment.meta_train.meta_train_stage`."""
    data = tuple(
        map(
            stack_trees,
            zip(
                *(cnp_data(env, norml_cfg, cnp_cfg, dataset_dir(out, seeds, i)) for i in range(len(seeds))),
                strict=True,
            ),
        )
    )
    training = CNPTraining(env, cnp_cfg, data, seeds, mesh)
    checkpoint = ChunkCheckpoint(STAGE.checkpoint_path(out), STAGE.log_path(out), training.n_chunks, identity)
    state, done_chunks, history = checkpoint.resume(training.initial, STAGE.label)
    progress = progress or RunProgress((STAGE.label,))
    state, history = training.run_chunks(
        state,
        done_chunks,
        history,
        on_chunk=checkpoint.save,
        progress_fn=progress_lines(progress, STAGE.label, STAGE.unit, cnp_cfg.steps_per_chunk),
    )
    progress.stage_done(STAGE.label)
    return state.model, history
