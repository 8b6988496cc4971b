"""The offline dataset: every logged ``(s, a, s')`` of meta-training, grouped per task batch.

On disk a dataset is a folder::

    meta.json          format, version, environment, dimensions, counts, seed, library versions,
                       the logging rate (``log_every_iterations``) and precision
                       (``storage_dtype``), and the list of shards with their SHA-256, last
                       iteration and largest rounding error per stored field
    shard_00000.npz    obs, next_obs [n, R, T, obs_dim] and action [n, R, T, act_dim] in the
    shard_00001.npz    storage dtype (float32 or float16); mask, done [n, R, T] bool;
    ...                task_id, iteration [n] int32; task_descriptor [n] float32 (diagnostics
                       only: no model reads it)

One row ``n`` is one task batch ``B_i``: the ``R`` logged rollouts of one task in one logged
meta-iteration (pre-update rollouts first). Each shard and ``meta.json`` are written atomically
and ``meta.json`` lists a shard only once it is complete, so a crash never leaves a listed shard
half-written. Loading checks the format, the dimensions against the environment, every checksum
and that all values are finite; the loaded arrays are float32 whatever the storage dtype.
"""

from __future__ import annotations

import contextlib
import io
import platform
from importlib import metadata
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mwcnp_jax.io import (
    FileFormatError,
    atomic_write_bytes,
    atomic_write_json,
    read_json,
    sha256_bytes,
)
from mwcnp_jax.schemas import DATASET_META, check

FORMAT = "mwcnp-offline-dataset"
FORMAT_VERSION = 2
SHARD_FIELDS = ("obs", "action", "next_obs", "mask", "done", "task_id", "iteration", "task_descriptor")
STORED_FIELDS = ("obs", "action", "next_obs")  # kept in the storage dtype; the rest keep theirs
STORAGE_DTYPES = ("float32", "float16")


class DatasetError(FileFormatError):
    """A dataset is missing, corrupted, or does not fit the environment."""


class OfflineDataset(NamedTuple):
    """A loaded dataset, transitions flattened per task batch: ``[batches, R * T, ...]``."""

    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    mask: np.ndarray  # [batches, R * T] bool: a real transition (not after termination)
    done: np.ndarray  # [batches, R * T] bool: the transition ended its episode
    task_id: np.ndarray  # [batches]
    iteration: np.ndarray  # [batches]
    task_descriptor: np.ndarray  # [batches]

    @property
    def n_batches(self) -> int:
        return self.obs.shape[0]

    @property
    def n_transitions(self) -> int:
        return int(self.mask.sum())

    def split(self, validation_fraction: float) -> tuple[OfflineDataset, OfflineDataset]:
        """Split by task batch: the last ``validation_fraction`` of batches is held out."""
        n_val = max(1, int(round(self.n_batches * validation_fraction)))
        if n_val >= self.n_batches:
            raise DatasetError(f"dataset has {self.n_batches} task batches: too few to split")
        head = OfflineDataset(*(x[:-n_val] for x in self))
        tail = OfflineDataset(*(x[-n_val:] for x in self))
        return head, tail


def library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "flax", "optax", "numpy", "mujoco", "mujoco-mjx"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[name] = metadata.version(name)
    return versions


def check_meta(meta: dict, root: Path, advice: str = "", **expected) -> None:
    """Raise :class:`DatasetError` unless ``meta`` is this library's format and version and has
    every ``expected`` value (``None``: any); ``advice`` ends the message of a mismatch."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{root} is not an mwcnp_jax offline dataset")
    if meta.get("format_version") != FORMAT_VERSION:
        raise DatasetError(
            f"dataset {root} has format version {meta.get('format_version')}, "
            f"this library reads version {FORMAT_VERSION}"
        )
    try:
        check(meta, DATASET_META, f"dataset metadata {root / 'meta.json'}")
    except FileFormatError as err:
        raise DatasetError(str(err)) from None
    for key, want in expected.items():
        if want is not None and meta.get(key) != want:
            raise DatasetError(f"dataset {root} has {key}={meta.get(key)!r}, expected {want!r}{advice}")


def check_storage_dtype(storage_dtype: str) -> None:
    if storage_dtype not in STORAGE_DTYPES:
        raise ValueError(
            f"unknown dataset storage dtype {storage_dtype!r}; choose one of {', '.join(STORAGE_DTYPES)}"
        )


def _stored(values: np.ndarray, storage_dtype: str, key: str, where: str) -> tuple[np.ndarray, float]:
    """``values`` cast to the storage dtype -> (stored array, largest absolute rounding error)."""
    with np.errstate(over="ignore"):  # an overflow is reported below, by name
        stored = np.asarray(values).astype(storage_dtype)
    if not np.all(np.isfinite(stored)):
        limit = "" if storage_dtype == "float32" else f" or beyond the {storage_dtype} range"
        raise DatasetError(f"{where}: {key} holds NaN or Inf values{limit}")
    error = np.abs(stored.astype(np.float64) - np.asarray(values, np.float64))
    return stored, float(error.max(initial=0.0))


class DatasetWriter:
    """Appends shards to a dataset folder; resumable (``truncate`` drops shards past a point).

    ``log_every_iterations`` is recorded (the caller logs every k-th meta-iteration);
    ``storage_dtype`` is the dtype the observations and actions are stored in; ``extra_meta``
    joins a new dataset's ``meta.json`` (a run records what made it there).
    """

    def __init__(
        self,
        root,
        *,
        env_name: str,
        obs_dim: int,
        act_dim: int,
        horizon: int,
        rollouts_per_batch: int,
        seed: int,
        log_every_iterations: int = 1,
        storage_dtype: str = "float32",
        extra_meta: dict | None = None,
    ):
        check_storage_dtype(storage_dtype)
        self.root = Path(root)
        meta_path = self.root / "meta.json"
        if meta_path.exists():
            self.meta = read_json(meta_path, "dataset metadata")
            check_meta(
                self.meta,
                self.root,
                " (this run's): use another output folder",
                env=env_name,
                obs_dim=obs_dim,
                act_dim=act_dim,
                horizon=horizon,
                rollouts_per_batch=rollouts_per_batch,
                log_every_iterations=log_every_iterations,
                storage_dtype=storage_dtype,
            )
        else:
            self.meta = {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "env": env_name,
                "obs_dim": obs_dim,
                "act_dim": act_dim,
                "horizon": horizon,
                "rollouts_per_batch": rollouts_per_batch,
                "seed": seed,
                "log_every_iterations": log_every_iterations,
                "storage_dtype": storage_dtype,
                "versions": library_versions(),
                "n_batches": 0,
                "n_transitions": 0,
                "shards": [],
                "complete": False,
                **(extra_meta or {}),
            }
            self._write_meta()

    @property
    def n_shards(self) -> int:
        return len(self.meta["shards"])

    def _write_meta(self) -> None:
        """Write ``meta.json``, its totals summed from the shard list."""
        for total in ("n_batches", "n_transitions"):
            self.meta[total] = sum(s[total] for s in self.meta["shards"])
        atomic_write_json(self.root / "meta.json", self.meta)

    def truncate(self, n_iterations: int) -> None:
        """Forget the shards holding meta-iterations from ``n_iterations`` on (after resuming from
        the checkpoint taken after that many iterations)."""
        self.meta["shards"] = [s for s in self.meta["shards"] if s["last_iteration"] < n_iterations]
        self.meta["complete"] = False
        self._write_meta()

    def append(self, **arrays: np.ndarray) -> None:
        """Write one shard of task batches (fields of :data:`SHARD_FIELDS`, leading axis ``n``)."""
        missing = set(SHARD_FIELDS) - set(arrays)
        if missing:
            raise ValueError(f"shard lacks fields {sorted(missing)}")
        where = f"new shard for {self.root}"
        shard = {k: np.asarray(arrays[k]) for k in SHARD_FIELDS}
        _check_shard(shard, self.meta, where)
        rounding = {}
        for key in STORED_FIELDS:
            shard[key], rounding[key] = _stored(shard[key], self.meta["storage_dtype"], key, where)
        name = f"shard_{self.n_shards:05d}.npz"
        buffer = io.BytesIO()
        np.savez(buffer, **shard)  # type: ignore[arg-type]  # numpy's stub reads **kwds as allow_pickle
        payload = buffer.getvalue()
        atomic_write_bytes(self.root / name, payload)
        self.meta["shards"].append(
            {
                "file": name,
                "n_batches": int(shard["obs"].shape[0]),
                "n_transitions": int(shard["mask"].sum()),
                "sha256": sha256_bytes(payload),
                "last_iteration": int(shard["iteration"].max()),
                "max_abs_rounding_error": rounding,
            }
        )
        self._write_meta()

    def finish(self) -> None:
        self.meta["complete"] = True
        self._write_meta()


def _check_shard(shard: dict, meta: dict, where: str, stored: bool = False) -> None:
    """Shapes and finiteness of a shard's fields; ``stored``: also the dtypes of a shard read
    back (the storage dtype for :data:`STORED_FIELDS`)."""
    n = shard["obs"].shape[0]
    r, t = meta["rollouts_per_batch"], meta["horizon"]
    expected = {
        "obs": (n, r, t, meta["obs_dim"]),
        "next_obs": (n, r, t, meta["obs_dim"]),
        "action": (n, r, t, meta["act_dim"]),
        "mask": (n, r, t),
        "done": (n, r, t),
        "task_id": (n,),
        "iteration": (n,),
        "task_descriptor": (n,),
    }
    for key, shape in expected.items():
        if shard[key].shape != shape:
            raise DatasetError(f"{where}: {key} has shape {shard[key].shape}, expected {shape}")
    for key in STORED_FIELDS if stored else ():
        if shard[key].dtype != np.dtype(meta["storage_dtype"]):
            raise DatasetError(
                f"{where}: {key} is stored as {shard[key].dtype}, the dataset's "
                f"metadata says {meta['storage_dtype']}"
            )
    for key in ("obs", "action", "next_obs", "task_descriptor"):
        if not np.all(np.isfinite(shard[key])):
            raise DatasetError(f"{where}: {key} holds NaN or Inf values")


def load_dataset(
    root, *, env_name: str | None = None, obs_dim: int | None = None, act_dim: int | None = None, **expected
) -> OfflineDataset:
    """Read and validate a dataset folder -> :class:`OfflineDataset` (float32 arrays).

    ``expected``: further metadata the dataset must have, e.g. ``storage_dtype="float16"``,
    ``log_every_iterations=10`` or ``rollouts_per_batch=2`` (``None``: any). Raises
    :class:`DatasetError` naming the problem: missing folder or file, another format or version,
    another environment, dimensions, rate or precision, a checksum mismatch, wrong shapes or
    dtypes, NaN or Inf.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} does not exist")
    meta = read_json(root / "meta.json", "dataset metadata")
    check_meta(meta, root, env=env_name, obs_dim=obs_dim, act_dim=act_dim, **expected)
    if not meta.get("shards"):
        raise DatasetError(f"dataset {root} holds no shards")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in SHARD_FIELDS}
    for entry in meta["shards"]:
        path = root / entry["file"]
        if not path.is_file():
            raise DatasetError(f"dataset shard {path} is missing")
        raw = path.read_bytes()
        if sha256_bytes(raw) != entry["sha256"]:
            raise DatasetError(f"dataset shard {path} is corrupted or truncated (checksum mismatch)")
        try:
            with np.load(io.BytesIO(raw)) as npz:
                shard = {k: npz[k] for k in SHARD_FIELDS}
        except Exception as err:
            raise DatasetError(f"dataset shard {path} is unreadable ({err})") from None
        _check_shard(shard, meta, f"dataset shard {path}", stored=True)
        for k in SHARD_FIELDS:
            parts[k].append(shard[k])
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    for key in STORED_FIELDS:
        arrays[key] = arrays[key].astype(np.float32)
    flat = lambda x: x.reshape(x.shape[0], -1, *x.shape[3:])
    return OfflineDataset(
        obs=flat(arrays["obs"]),
        action=flat(arrays["action"]),
        next_obs=flat(arrays["next_obs"]),
        mask=flat(arrays["mask"]),
        done=flat(arrays["done"]),
        task_id=arrays["task_id"],
        iteration=arrays["iteration"],
        task_descriptor=arrays["task_descriptor"],
    )
