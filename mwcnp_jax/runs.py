"""A finished run folder opened for research code: ``load_run(path)``.

run = load_run("runs/point")                                           # after python -m experiments.point
params = jax.tree_util.tree_map(lambda x: x[0], run.meta_params)        # the first seed
act = jax.jit(make_networks(run.env, run.norml).act_fn(params.policy))  # act(key, obs)
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

from mwcnp_jax.cnp import CNP, CNPConfig, CNPModel, Normalizer
from mwcnp_jax.envs import env_class
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.experiment.stages import stage_chunks
from mwcnp_jax.experiment.state import load_finished_checkpoints
from mwcnp_jax.io import FileFormatError, read_json
from mwcnp_jax.norml import MetaParams, NormlConfig
from mwcnp_jax.results.migrate import upgrade_config


class Run(NamedTuple):
    """What a finished run trained; every tree has a leading ``[seeds]`` axis."""

    env: Environment
    config: dict  # the run's config.json
    norml: NormlConfig
    meta_params: MetaParams
    cnp: CNP
    cnp_model: CNPModel
    normalizer: Normalizer  # the CNP's dataset statistics (also cnp_model.normalizer)


def _init_fields(cls: type, record: dict) -> dict:
    """The items of a ``config.json`` section ``record`` that are init fields of ``cls`` (lists
    back to tuples). Keys that are facts of ``cls`` rather than fields (an env's ``obs_dim``,
    written by earlier versions) are left out; any other key is refused, so a field renamed or
    removed since the run was written is not silently replaced by its default."""
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(k for k in record if k not in names and not hasattr(cls, k))
    if unknown:
        raise FileFormatError(
            f"{cls.__name__} has no field {', '.join(map(repr, unknown))} "
            "(written by another version of mwcnp_jax?)"
        )
    return {k: tuple(v) if isinstance(v, list) else v for k, v in record.items() if k in names}


def _from_record(cls: type, record: dict) -> Any:
    """A config dataclass from its ``config.json`` section."""
    return cls(**_init_fields(cls, record))


def env_from_record(record: dict) -> Environment:
    """The environment of a run's ``config.json`` ``env`` section (``name`` picks its class)."""
    return _from_record(env_class(record["name"]), record)


def _section_classes(record: dict) -> dict[str, type]:
    """The config dataclass of each nested section of a run's ``config.json`` ``record``."""
    from mwcnp_jax.adapt import EvalConfig

    return {
        "env": env_class(record["env"]["name"]),
        "norml": NormlConfig,
        "cnp": CNPConfig,
        "eval": EvalConfig,
    }


def _section(record: dict, name: str) -> dict:
    """Section ``name`` of a run's ``config.json`` ``record`` (:func:`~mwcnp_jax.results.migrate.upgrade_config`)."""
    return upgrade_config(record)[name]


def config_sections(record: dict) -> dict:
    """The nested config dataclasses of a run's ``config.json`` ``record``: env, norml, cnp, eval."""
    return {name: _from_record(cls, _section(record, name)) for name, cls in _section_classes(record).items()}


def check_record_fields(record: dict) -> None:
    """Refuse (``FileFormatError``) a run's ``config.json`` ``record`` with a key that is neither
    a field nor a fact of its section, without building the config (its env may need an engine
    this machine lacks, as a run trained on Warp evaluated on native MuJoCo does)."""
    from mwcnp_jax.config import ExperimentConfig

    _init_fields(ExperimentConfig, record)
    for name, cls in _section_classes(record).items():
        _init_fields(cls, _section(record, name))


def run_seeds(record: dict) -> tuple[int, ...]:
    """The training seeds of a run's ``config.json`` ``record``."""
    return tuple(range(record["seed"], record["seed"] + record["seeds"]))


def config_from_record(record: dict, spec=None) -> Any:
    """The :class:`mwcnp_jax.config.ExperimentConfig` a run's ``config.json`` ``record``
    describes, with the experiment's ``spec`` (not part of the file; ``None``: a spec of no test
    settings, which checks every field but the settings). Every field is checked as a config
    built in code is (``ValueError`` naming the field)."""
    from mwcnp_jax.config import ExperimentConfig, ExperimentSpec

    if spec is None:
        spec = ExperimentSpec(metric="", settings=(), paper={}, figures=())
    nested = config_sections(record)
    top = {
        k: v
        for k, v in _init_fields(ExperimentConfig, record).items()
        if k not in nested and k not in ("out", "reuse_training_from")
    }
    return ExperimentConfig(**top, **nested, spec=spec)


def read_run_config(path: Path, env_overrides: dict | None = None) -> tuple[dict, Any]:
    """The ``config.json`` record of the run folder ``path`` and the config it describes
    (:func:`config_from_record`, no spec; ``env_overrides`` replaces fields of its ``env`` section,
    the record keeps the file's values). Raises :class:`RunFolderError` where ``path`` holds no
    run and :class:`FileFormatError` where its ``config.json`` is not a run config one can use
    (a missing section, a field of the wrong type, a value no run can use), naming the file."""
    from mwcnp_jax.run_folder import RunFolderError

    config_path = path / "config.json"
    if not path.is_dir() or not config_path.is_file():
        raise RunFolderError(f"{path} is not a run folder (it holds no config.json)")
    record = read_json(config_path, "run config")
    if not isinstance(record, dict) or not isinstance(record.get("env"), dict) or "name" not in record["env"]:
        raise RunFolderError(
            f"{path} is not a run folder ({config_path} is not a run config: no env section)"
        )
    try:
        return record, config_from_record({**record, "env": {**record["env"], **(env_overrides or {})}})
    except FileFormatError as err:
        raise FileFormatError(f"{config_path}: {err}") from None
    except (KeyError, TypeError, ValueError) as err:
        what = f"no field {err}" if isinstance(err, KeyError) else str(err)
        raise FileFormatError(f"{config_path}: {what}") from None


def load_run(path: str | Path, env_overrides: dict | None = None) -> Run:
    """The env, config, meta-policy parameters, CNP and normaliser of the finished run in ``path``
    (its ``config.json`` and ``checkpoints/``); pure pytrees, ready to ``jit``. ``env_overrides``
    replaces fields of the ``env`` section before the env is built (``{"backend": "auto"}``: the
    Walker's physics engine; ``config`` keeps the file's values). A folder that holds no run raises :class:`~mwcnp_jax.run_folder.RunFolderError`, a ``config.json`` one
    cannot use :class:`FileFormatError`."""
    path = Path(path)
    config, cfg = read_run_config(path, env_overrides)
    env, norml, cnp_cfg = cfg.env, cfg.norml, cfg.cnp
    seeds = cfg.seed_list
    meta_params, cnp_model, _, _ = load_finished_checkpoints(
        path, env, norml, cnp_cfg, seeds, stage_chunks(cfg)
    )
    cnp = CNP(env.obs_dim, env.act_dim, cnp_cfg)
    return Run(env, config, norml, meta_params, cnp, cnp_model, cnp_model.normalizer)
