"""The config record: what a run's ``config.json`` holds, written and read here, and which of
its fields decide what is trained, what is evaluated and what only logs.

A record is the config as JSON (:func:`config_record`); its training fields, one level flattened
(``"cnp.n_steps"``, :func:`training_fields`), decide whether a stored checkpoint, dataset or
evaluation batch belongs to a config (:func:`run_identity`, :func:`evaluation_identity`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from mwcnp_jax.config import ExperimentConfig
from mwcnp_jax.schemas import config_schema, read_checked

VOLATILE_FIELDS = ("out", "overwrite", "spec", "eval_share")
"""Not part of a run's record: ``spec`` is fixed by the experiment, ``eval_share`` says which
process computes what."""
EVALUATION_ONLY_FIELDS = ("eval", "reuse_training_from")
"""Change what is evaluated, not what is trained."""
LOGGING_ONLY_FIELDS = ("diagnostics_every", "max_diverged_fraction")
"""Change what is logged or checked, not what is trained."""
ENGINE_FIELDS = ("env.backend", "env.warp_max_worlds")
"""Choose the engine that steps the same physics, not the model: an evaluation-only run may test
the trained models on another engine (the record names the evaluation's, each chunk the
training's)."""


def jsonable(obj: Any) -> Any:
    """Dataclasses (recursively), tuples and paths as JSON values: dicts, lists, strings."""
    if dataclasses.is_dataclass(obj):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [jsonable(x) for x in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def config_record(cfg: ExperimentConfig) -> dict:
    """What ``config.json`` holds: ``cfg`` but for its volatile fields, with the environment's
    name (a fixed fact of its class, not a field) first in its section."""
    record = jsonable(cfg)
    for volatile in VOLATILE_FIELDS:
        record.pop(volatile, None)
    record["env"] = {"name": cfg.env.name, **record["env"]}
    return record


def read_config_record(path: Path, cfg: ExperimentConfig) -> dict:
    """A run's ``config.json``, checked against the schema of ``cfg``'s config type
    (``FileFormatError`` naming the file and field)."""
    schema = config_schema(type(cfg), skip=VOLATILE_FIELDS, field_types={"env": type(cfg.env)})
    return read_checked(path, "run config", schema)


def training_fields(record: dict) -> dict:
    """A config record without its evaluation- and logging-only fields, one level flattened
    (``"cnp.n_steps"``)."""
    flat = {}
    for name, value in record.items():
        if name in EVALUATION_ONLY_FIELDS + LOGGING_ONLY_FIELDS:
            continue
        if isinstance(value, dict):
            flat.update({f"{name}.{field}": v for field, v in value.items()})
        else:
            flat[name] = value
    return flat


def without_engine(fields: dict) -> dict:
    """Flattened training fields ``fields`` but for the physics engine's (``ENGINE_FIELDS``)."""
    return {k: v for k, v in fields.items() if k not in ENGINE_FIELDS}


def run_identity(cfg: ExperimentConfig) -> dict:
    """What a run's checkpoints, datasets and evaluation batches are made under, recorded in
    each (``"run"``; an evaluation batch's ``identity`` holds it): the training fields of its
    config record (:func:`training_fields`), the seeds included, but for the physics engine."""
    return without_engine(training_fields(config_record(cfg)))


def identity_of_record(record: dict) -> dict:
    """A config record but for its logging-only fields: what decides an evaluation batch."""
    return {k: v for k, v in record.items() if k not in LOGGING_ONLY_FIELDS}


def evaluation_identity(cfg: ExperimentConfig) -> dict:
    """What, beside the trained models and the batch, decides an evaluation batch's result: the
    run's config record but for its logging-only fields."""
    return identity_of_record(config_record(cfg))


def recorded_with_defaults(cfg, saved: dict, wanted: dict) -> dict:
    """A flattened training record ``saved`` with every field of ``wanted`` it lacks at that
    field's default in ``cfg``'s config classes: a run recorded before a setting existed ran with
    its default."""
    return {**{k: field_default(cfg, k) for k in wanted if k not in saved}, **saved}


def field_default(cfg, dotted: str):
    """The dataclass default of ``cfg``'s field ``"group.name"`` or ``"name"``, as recorded."""
    *groups, name = dotted.split(".")
    owner = cfg
    for group in groups:
        owner = getattr(owner, group)
    field = {f.name: f for f in dataclasses.fields(owner)}[name]
    if field.default is not dataclasses.MISSING:
        return jsonable(field.default)
    if field.default_factory is not dataclasses.MISSING:
        return jsonable(field.default_factory())
    return None


def training_differences(saved: dict, wanted: dict, may_differ: tuple[str, ...] = ENGINE_FIELDS) -> list[str]:
    """The fields of two flattened training records (:func:`training_fields`) that differ,
    sorted: every field either record has but those in ``may_differ`` (by default the physics
    engine, ``ENGINE_FIELDS``, which steps the same physics)."""
    keys = saved.keys() | wanted.keys()
    return sorted(k for k in keys if saved.get(k) != wanted.get(k) and k not in may_differ)
