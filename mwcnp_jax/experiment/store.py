"""The evaluation-batch store: the finished task batches of an evaluation, one checkpoint each,
so that an interrupted evaluation loses one batch at most and shares of it can be computed apart.

    store = EvaluationStore(out / "evaluation", identity)
    key = store.key(setting, batch, task_ids, size, models)   # what the batch must match to be reused
    part = store.get(key, template)                      # None: missing, damaged or another key
    store.put(key, part, computed)                       # computed: git, device, seconds
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from flax import serialization

from mwcnp_jax.checkpoint import load_checkpoint, read_checkpoint_meta, read_checkpoint_tree, save_checkpoint
from mwcnp_jax.experiment.record import identity_of_record
from mwcnp_jax.experiment.stages import EVALUATION
from mwcnp_jax.io import FileFormatError, read_json, sha256_bytes
from mwcnp_jax.sharding import to_host

log = logging.getLogger("mwcnp_jax")


def models_digest(meta_params, cnp_model) -> str:
    """SHA-256 of the trained models' bytes: which models an evaluation batch was computed with."""
    return sha256_bytes(serialization.to_bytes(to_host((meta_params, cnp_model))))


def batch_identity(
    identity: dict | None, setting: str, task_ids: np.ndarray, size: int, models: str | None
) -> dict:
    """The metadata a stored evaluation batch must carry to be reused: ``identity`` (what else
    decides the result: the config), the setting, the batch's target task ids, the compiled batch
    size (it changes the draws of ``rbg`` keys) and the models' digest."""
    return {
        "identity": identity,
        "setting": setting,
        "task_ids": task_ids.tolist(),
        "size": size,
        "models": models,
    }


class BatchKey(NamedTuple):
    """A stored batch's file ``name`` and the metadata ``meta`` it must carry to be reused."""

    name: str
    meta: dict


def _without_computed(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k != "computed"}


class EvaluationStore:
    """The batches in ``folder`` (created on the first :meth:`put`), each computed under
    ``identity`` (:func:`mwcnp_jax.experiment.record.evaluation_identity` of the run's config)."""

    def __init__(self, folder: Path, identity: dict | None = None):
        self.folder, self.identity = Path(folder), identity

    def key(
        self, setting: str, batch: np.ndarray, task_ids: np.ndarray, size: int, models: str | None
    ) -> BatchKey:
        """The key of the batch of target-task indices ``batch [tasks]`` (their task ids
        ``task_ids [tasks]``) of ``setting``: the file ``<setting>_tasks_<first>-<last>.ckpt``
        (first and last index) and the metadata of :func:`batch_identity`."""
        name = f"{setting}_tasks_{batch[0]}-{batch[-1]}.ckpt"
        return BatchKey(name, batch_identity(self.identity, setting, task_ids, size, models))

    def path(self, key: BatchKey) -> Path:
        """The file of the batch of ``key``."""
        return self.folder / key.name

    def get(self, key: BatchKey, template: Callable[[], object]):
        """The batch stored under ``key``, restored into ``template()`` (called only where a
        matching file exists), else None: missing, unreadable or stored under another key (the
        caller computes it again)."""
        path = self.path(key)
        try:
            if not path.exists() or _without_computed(read_checkpoint_meta(path)) != key.meta:
                return None
            return load_checkpoint(path, template())[0]
        except FileFormatError as err:
            log.warning("evaluation batch %s is computed again: %s", path.name, err)
            return None

    def put(self, key: BatchKey, part, computed: dict) -> None:
        """Store batch ``part`` (a host tree) under ``key``, with ``computed`` (what computed it:
        git state, device, seconds) beside the key, not part of what it must match."""
        save_checkpoint(self.path(key), part, {**key.meta, "computed": computed})

    def metadata(self) -> Iterator[tuple[Path, dict]]:
        """``(path, metadata)`` of every readable stored batch, in file-name order."""
        for path in sorted(self.folder.glob("*.ckpt")):
            try:
                yield path, read_checkpoint_meta(path)
            except FileFormatError:
                continue

    def computed(self, models: str) -> list[dict]:
        """The ``"computed"`` records (git state, device, seconds) of the batches stored for this
        identity with the models of digest ``models`` (:func:`models_digest`), in file-name order;
        batches saved before these were recorded are left out."""
        return [
            meta["computed"]
            for _, meta in self.metadata()
            if meta.get("identity") == self.identity and meta.get("models") == models and "computed" in meta
        ]

    def returns(self) -> dict[str, dict]:
        """The stored batches of this identity, joined in task order
        -> ``{setting: {"task_ids": [tasks], "returns": {method: [seeds, tasks, eval_seeds]}}}``.

        Raises :class:`FileFormatError` where no batch of this identity is stored, or where the
        batches were computed with more than one set of trained models."""
        batches: dict[str, list[tuple[list[int], dict]]] = {}
        models = set()
        for path in sorted(self.folder.glob("*.ckpt")):
            tree, meta = read_checkpoint_tree(path)
            if meta.get("identity") != self.identity:
                continue  # computed under an earlier eval config of this run; resuming recomputes it
            models.add(meta.get("models"))
            batches.setdefault(meta["setting"], []).append((meta["task_ids"], tree["returns"]))
        where = self.folder.parent
        if not batches:
            raise FileFormatError(f"{where} holds no evaluation batch computed for its config.json")
        if len(models) > 1:
            raise FileFormatError(
                f"{where}: its evaluation batches were computed with {len(models)} sets of trained models"
            )
        stored = {}
        for setting, parts in batches.items():
            parts.sort(key=lambda part: part[0][0])
            stored[setting] = {
                "task_ids": [int(i) for ids, _ in parts for i in ids],
                "returns": {
                    m: np.concatenate([np.asarray(r[m]) for _, r in parts], axis=1) for m in parts[0][1]
                },
            }
        return stored


def padded_template(shapes, n_kept: int):
    """Zeros of a padded batch's output ``shapes`` (``jax.eval_shape``, leaves ``[seeds, size,
    ...]``) cut to its first ``n_kept`` tasks: what a stored batch restores into."""
    return jax.tree_util.tree_map(lambda s: np.zeros((s.shape[0], n_kept, *s.shape[2:]), s.dtype), shapes)


def stored_evaluation(out: Path) -> dict[str, dict]:
    """What the unfinished evaluation of the run in ``out`` has stored so far: the batches in
    ``out/evaluation`` computed for the run's ``config.json`` (:meth:`EvaluationStore.returns`)."""
    identity = identity_of_record(read_json(out / "config.json", "run config"))
    return EvaluationStore(out / EVALUATION, identity).returns()
