"""Checkpoints of any pytree: flax's msgpack serialisation, a checksum, atomic replacement.

A checkpoint file is a msgpack map ``{"format", "version", "meta", "sha256", "payload"}``, with
``payload = flax.serialization.to_bytes(tree)`` and ``meta`` a JSON text; ``sha256`` covers both
(:func:`checksum`; files of version 1 covered the payload alone and are still read). Loading needs
a target tree of the same structure (``from_bytes`` restores into it) and refuses a truncated,
corrupted, edited or foreign file by name.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

from mwcnp_jax.io import FileFormatError, atomic_write_bytes, sha256_bytes

FORMAT = "mwcnp-checkpoint"
VERSION = 2
READABLE_VERSIONS = (1, 2)


def checksum(version: int, meta_text: str, payload: bytes) -> str:
    """The ``sha256`` a checkpoint of ``version`` carries: of the metadata's UTF-8 bytes (their
    length first, as 8 bytes) and the payload; version 1's of the payload alone."""
    if version == 1:
        return sha256_bytes(payload)
    meta_bytes = meta_text.encode()
    return sha256_bytes(len(meta_bytes).to_bytes(8, "little") + meta_bytes + payload)


def save_checkpoint(path, tree: Any, meta: dict | None = None) -> None:
    payload = serialization.to_bytes(tree)
    meta_text = json.dumps(meta or {})
    record = {
        "format": FORMAT,
        "version": VERSION,
        "meta": meta_text,
        "sha256": checksum(VERSION, meta_text, payload),
        "payload": payload,
    }
    atomic_write_bytes(path, serialization.msgpack_serialize(record))


def _read_record(path: Path) -> dict:
    """The checked msgpack record of a checkpoint file (format, version, checksum, meta JSON)."""
    if not path.is_file():
        raise FileFormatError(f"checkpoint {path} does not exist")
    try:
        record = serialization.msgpack_restore(path.read_bytes())
    except Exception:
        raise FileFormatError(f"checkpoint {path} is truncated or corrupted (not msgpack)") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise FileFormatError(f"checkpoint {path} is not an mwcnp_jax checkpoint")
    version = record.get("version")
    if version not in READABLE_VERSIONS:
        raise FileFormatError(f"checkpoint {path} has format version {version}, expected {VERSION}")
    payload, meta_text = record.get("payload", b""), record.get("meta")
    if (
        not isinstance(payload, bytes)
        or not isinstance(meta_text, str)
        or checksum(version, meta_text, payload) != record.get("sha256")
    ):
        raise FileFormatError(f"checkpoint {path} is corrupted or edited (checksum mismatch)")
    try:
        meta = json.loads(record["meta"])
    except (KeyError, TypeError, json.JSONDecodeError):
        meta = None
    if not isinstance(meta, dict):
        raise FileFormatError(f"checkpoint {path}: its metadata is not a JSON object")
    record["meta"] = meta
    return record


def read_checkpoint_meta(path) -> dict:
    """The metadata of the checkpoint ``path``, after checking the file whole (no restore)."""
    return _read_record(Path(path))["meta"]


def read_checkpoint_tree(path) -> tuple[dict, dict]:
    """The tree saved in ``path`` as flax's state dict (nested dicts of numpy arrays), with its
    metadata: for reading a checkpoint whose model is not at hand -> ``(state dict, meta)``."""
    path = Path(path)
    record = _read_record(path)
    try:
        tree = serialization.msgpack_restore(record["payload"])
    except Exception:
        raise FileFormatError(f"checkpoint {path}: its payload is not a msgpack tree") from None
    return tree, record["meta"]


def load_checkpoint(path, target: Any) -> tuple[Any, dict]:
    """Restore ``path`` into the structure of ``target`` -> ``(tree, meta)``."""
    path = Path(path)
    record = _read_record(path)
    try:
        tree = serialization.from_bytes(target, record["payload"])
    except Exception as err:
        raise FileFormatError(f"checkpoint {path} does not match the expected model ({err})") from None
    want = [np.shape(x) for x in jax.tree_util.tree_leaves(target)]
    got = [np.shape(x) for x in jax.tree_util.tree_leaves(tree)]
    if want != got:
        raise FileFormatError(f"checkpoint {path} holds arrays of other shapes than this config's model")
    return tree, record["meta"]
