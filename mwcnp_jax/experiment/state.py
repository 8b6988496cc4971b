"""The states a run's training stages start from, and the finished checkpoints they leave.

Below both the stages (:mod:`mwcnp_jax.experiment`) and the loading of finished runs
(:mod:`mwcnp_jax.runs`): seeds' root keys per stage, the initial meta-train and CNP states, and
the checks a finished checkpoint must pass.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from mwcnp_jax.checkpoint import load_checkpoint, read_checkpoint_meta
from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer, Normalizer
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.experiment.stages import Stage
from mwcnp_jax.io import FileFormatError
from mwcnp_jax.norml import MetaTrainer, NormlConfig
from mwcnp_jax.rollout import stack_trees
from mwcnp_jax.run_folder import RunFolderError
from mwcnp_jax.schemas import CHECKPOINT_META, check


def checkpoint_meta(path: Path, n_chunks: int) -> dict:
    """The checked metadata of a stage's checkpoint of ``n_chunks`` chunks (file checked whole)."""
    meta = check(read_checkpoint_meta(path), CHECKPOINT_META, f"checkpoint {path} metadata")
    if meta["chunks_done"] > n_chunks:
        raise FileFormatError(
            f"checkpoint {path} metadata: $.chunks_done={meta['chunks_done']} "
            f"exceeds this config's {n_chunks} chunks"
        )
    return meta


def seed_map(fn, n_seeds: int):
    """``jax.vmap(fn)`` over a leading seed axis of every argument; for one seed, index and
    re-stack instead, so a single-seed run computes exactly what the unbatched functions compute."""
    if n_seeds > 1:
        return jax.vmap(fn)

    def single(*args):
        first = lambda x: jax.tree_util.tree_map(lambda leaf: leaf[0], x)
        out = fn(*map(first, args))
        return jax.tree_util.tree_map(lambda leaf: leaf[None], out)

    return single


def seed_keys(seeds: tuple[int, ...], stage: Stage) -> jax.Array:
    """``[seeds]`` root keys of one stage: ``fold_in(PRNGKey(seed), stage)`` (its PRNG stream)."""
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), stage) for s in seeds])


def fold_all(keys: jax.Array, data: int) -> jax.Array:
    """``keys [n]`` each folded with ``data`` -> ``[n]`` keys."""
    return jax.vmap(lambda k: jax.random.fold_in(k, data))(keys)


def initial_meta_state(trainer: MetaTrainer, seeds: tuple[int, ...]):
    """The meta-train states of ``seeds`` before training (leaves ``[seeds, ...]``)."""
    return seed_map(trainer.init, len(seeds))(fold_all(seed_keys(seeds, Stage.META_TRAIN), 0))


def initial_cnp_state(trainer: CNPTrainer, seeds: tuple[int, ...], normalizers: Normalizer):
    """``normalizers`` with a leading ``[seeds]`` axis."""
    return seed_map(trainer.init, len(seeds))(fold_all(seed_keys(seeds, Stage.CNP_TRAIN), 0), normalizers)


def finished_checkpoint(path: Path, template, n_chunks: int, stage: str):
    """The state of a finished stage's checkpoint, restored into ``template`` -> ``(state, meta)``."""
    meta = checkpoint_meta(path, n_chunks)
    state, _ = load_checkpoint(path, template)
    if meta["chunks_done"] != n_chunks:
        raise RunFolderError(
            f"{stage} in {path.parent.parent} is not finished "
            f"({meta.get('chunks_done')} of {n_chunks} chunks)"
        )
    return state, meta


def initial_states(env: Environment, norml_cfg: NormlConfig, cnp_cfg: CNPConfig, seeds: tuple[int, ...]):
    """The meta-training and CNP training states of ``seeds`` before training (leaves
    ``[seeds, ...]``; the CNP's normalizer the identity): a run's checkpoints restore into them,
    and ``jax.eval_shape`` of this gives their shapes without computing them."""
    meta_state = initial_meta_state(MetaTrainer(env, norml_cfg), seeds)
    identity = Normalizer.identity(env.obs_dim, env.act_dim)
    cnp_trainer = CNPTrainer(CNP(env.obs_dim, env.act_dim, cnp_cfg))
    cnp_state = initial_cnp_state(cnp_trainer, seeds, stack_trees([identity] * len(seeds)))
    return meta_state, cnp_state


def load_finished_checkpoints(
    src: Path,
    env: Environment,
    norml_cfg: NormlConfig,
    cnp_cfg: CNPConfig,
    seeds: tuple[int, ...],
    n_chunks: dict[str, int],
):
    """The finished checkpoints of run folder ``src`` (``n_chunks``: as
    :func:`mwcnp_jax.experiment.stages.stage_chunks`)
    -> ``(meta params [seeds], CNP models [seeds], meta-training history, CNP history)``."""
    meta_template, cnp_template = initial_states(env, norml_cfg, cnp_cfg, seeds)
    meta, cnp = Stage.META_TRAIN, Stage.CNP_TRAIN
    meta_state, meta_meta = finished_checkpoint(
        meta.checkpoint_path(src), meta_template, n_chunks[str(meta.checkpoint)], "meta-training"
    )
    cnp_state, cnp_meta = finished_checkpoint(
        cnp.checkpoint_path(src), cnp_template, n_chunks[str(cnp.checkpoint)], "CNP training"
    )
    return meta_state.params, cnp_state.model, meta_meta["history"], cnp_meta["history"]
