"""The stages of a run, one table: name, PRNG stream, checkpoint, log and chunk count of each,
and where a run folder keeps them.

A run folder (``cfg.out``)::

    config.json            the resolved configuration (mwcnp_jax.experiment.record)
    logs/run.log           human-readable log;  logs/<stage log>  one stage's metrics, a row a line
    dataset/               the offline dataset meta-training logs (see mwcnp_jax.data)
    checkpoints/           <stage checkpoint>: the latest state of each training stage, with its
                           progress (dataset and checkpoints are not written by an
                           evaluation-only run, ``reuse_training_from``)
    evaluation/            the evaluation's finished task batches, one checkpoint each (removed
                           when results.json is written; mwcnp_jax.experiment.store)
    results.json           the results contract;  results.md  the table beside the paper
    figures/*.png          the figures
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Any

from mwcnp_jax.errors import MwcnpError

EVALUATION = "evaluation"
"""The run folder's subfolder of stored evaluation batches."""


class Stage(enum.IntEnum):
    """The stages of a run, in the order they run. ``int(stage)`` is the stage's PRNG stream:
    stage ``s`` of seed ``n`` draws its keys from ``fold_in(PRNGKey(n), s)``, so each stage's
    randomness is independent of the others'. ``label`` names the stage in logs and progress
    lines; ``checkpoint`` and ``log`` are its file names in ``checkpoints/`` and ``logs/`` (None
    for the evaluation, which stores batches instead); ``unit`` is what its chunks count."""

    label: str
    checkpoint: str | None
    log: str | None
    unit: str

    def __new__(cls, stream: int, label: str, checkpoint: str | None, log: str | None, unit: str) -> Stage:
        member = int.__new__(cls, stream)
        member._value_ = stream
        member.label, member.checkpoint, member.log, member.unit = label, checkpoint, log, unit
        return member

    META_TRAIN = (0, "meta-train", "meta.ckpt", "meta_train.jsonl", "it")
    CNP_TRAIN = (1, "cnp", "cnp.ckpt", "cnp.jsonl", "step")
    EVALUATE = (2, "evaluate", None, None, "batch")

    def chunks(self, cfg: Any) -> int:
        """Chunks of this training stage under ``cfg`` (an ``ExperimentConfig``). Raises
        ``MwcnpError`` for the evaluation, whose batches follow the device's free memory
        (:mod:`mwcnp_jax.experiment.batch_sizing`)."""
        if self is Stage.META_TRAIN:
            return meta_train_chunks(cfg.norml.n_iterations, cfg.meta_chunk_iterations)
        if self is Stage.CNP_TRAIN:
            return cnp_chunks(cfg.cnp)
        raise MwcnpError(f"stage {self.label} runs in batches, not chunks")

    def checkpoint_path(self, out: Path) -> Path:
        """This training stage's checkpoint in run folder ``out`` (``MwcnpError`` for the evaluation)."""
        if self.checkpoint is None:
            raise MwcnpError(f"stage {self.label} keeps no checkpoint")
        return out / "checkpoints" / self.checkpoint

    def log_path(self, out: Path) -> Path:
        """This training stage's metrics log (jsonl) in run folder ``out`` (``MwcnpError`` for the
        evaluation)."""
        if self.log is None:
            raise MwcnpError(f"stage {self.label} keeps no metrics log")
        return out / "logs" / self.log


TRAINING_STAGES = (Stage.META_TRAIN, Stage.CNP_TRAIN)
"""The stages that train, checkpoint after every chunk and log a row per chunk."""


def meta_train_chunks(n_iterations: int, chunk_iterations: int) -> int:
    """Chunks of meta-training: ``n_iterations`` (a multiple of ``chunk_iterations``) in chunks
    of ``chunk_iterations`` meta-iterations."""
    return n_iterations // chunk_iterations


def cnp_chunks(cnp_cfg: Any) -> int:
    """Chunks of CNP training under ``cnp_cfg`` (a ``CNPConfig``): ``n_steps // steps_per_chunk``."""
    return cnp_cfg.n_steps // cnp_cfg.steps_per_chunk


def stage_chunks(cfg: Any) -> dict[str, int]:
    """Chunks of each training stage under ``cfg``: ``{checkpoint file name: n_chunks}``."""
    return {str(stage.checkpoint): stage.chunks(cfg) for stage in TRAINING_STAGES}


def dataset_dir(out: Path, seeds: tuple[int, ...], index: int) -> Path:
    """``out/dataset`` for a single-seed run, ``out/dataset/seed_<seed>`` for each of several."""
    return out / "dataset" if len(seeds) == 1 else out / "dataset" / f"seed_{seeds[index]}"
