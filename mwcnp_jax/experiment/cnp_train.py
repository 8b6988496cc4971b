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
from mwcnp_jax.experiment.chunks import ChunkedStage, ProgressFn, check_skipped, chunk_summary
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


class CNPTraining(ChunkedStage):
    """CNP training of ``seeds`` under ``cnp_cfg`` from ``data = (normalizers, training sets,
    validation sets)``, each stacked over ``[seeds]`` (:func:`cnp_data` per seed, stacked), a
    :class:`~mwcnp_jax.experiment.chunks.ChunkedStage`: each chunk's row is its summary, its
    step and the validation losses; a new history starts with those before training
    (``{"step": 0, ...}``)."""

    stage = STAGE

    def __init__(self, env: Environment, cnp_cfg: CNPConfig, data: tuple, seeds: tuple[int, ...], mesh=None):
        normalizers, self.train_data, self.val_data = data
        self.cnp_cfg, self.n_seeds = cnp_cfg, len(seeds)
        trainer = CNPTrainer(CNP(env.obs_dim, env.act_dim, cnp_cfg), mesh)
        self.root_keys = seed_keys(seeds, STAGE)
        self.n_chunks, self.units_per_chunk = cnp_chunks(cnp_cfg), cnp_cfg.steps_per_chunk
        self.initial = initial_cnp_state(trainer, seeds, normalizers)
        run = lambda s, k, d: trainer.run(s, k, d, cnp_cfg.steps_per_chunk)
        self.run_chunk = jax.jit(seed_map(run, self.n_seeds))
        self.validate = jax.jit(seed_map(trainer.validation_losses, self.n_seeds))
        self.val_keys = fold_all(self.root_keys, 10**6)

    def before(self, state, done_chunks: int, history: list[dict]) -> None:
        """Refuse (``MemoryBudgetError``) a chunk that cannot fit the device's free memory; start
        a new history with the validation losses before training."""
        cfg = self.cnp_cfg
        if done_chunks < self.n_chunks:
            check_memory(
                self.run_chunk,
                (state, fold_all(self.root_keys, done_chunks + 1), self.train_data),
                f"a CNP chunk ({cfg.steps_per_chunk} steps x {cfg.batch_tasks} task batches x "
                f"{self.n_seeds} seeds, with the dataset on the device)",
                "lower cnp.batch_tasks, cnp.steps_per_chunk or --seeds",
            )
        if not history:
            history.append({"step": 0, **self.validation_row(state.model)})

    def validation_row(self, model) -> dict:
        """The validation losses of ``model [seeds]``, means over the seeds."""
        nll, bce = to_host(self.validate(model, self.val_keys, self.val_data))
        return {"validation_nll": float(np.mean(nll)), "validation_termination_bce": float(np.mean(bce))}

    def postfix(self, row: dict) -> dict:
        return {"val_nll": f"{row['validation_nll']:.3f}"}

    def step(self, state, chunk: int):
        state, metrics = self.run_chunk(state, fold_all(self.root_keys, chunk + 1), self.train_data)
        metrics, host_state = to_host((metrics, state))
        check_skipped(STAGE.label, metrics, chunk)
        row = chunk_summary(metrics, chunk)
        row.update(step=int(np.max(host_state.step)), **self.validation_row(state.model))
        return state, host_state, [row]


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
    return CNPTraining(env, cnp_cfg, data, seeds, mesh).run(progress_fn=progress_fn)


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
    checkpoint = training.checkpoint(out, identity)
    resumed = checkpoint.resume(training.initial, STAGE.label)
    state, history = training.run_saved(checkpoint, resumed, progress)
    return state.model, history
