"""The trained models of a finished run, loaded to be evaluated under another config's eval
settings (``reuse_training_from``); :func:`mwcnp_jax.runs.load_run` opens one for research code."""

from __future__ import annotations

from pathlib import Path

from mwcnp_jax.config import ExperimentConfig
from mwcnp_jax.experiment.record import (
    config_record,
    read_config_record,
    recorded_with_defaults,
    training_differences,
    training_fields,
)
from mwcnp_jax.experiment.stages import stage_chunks
from mwcnp_jax.experiment.state import load_finished_checkpoints
from mwcnp_jax.io import FileFormatError
from mwcnp_jax.run_folder import RunFolderError
from mwcnp_jax.runs import check_record_fields


def load_trained(src: Path, cfg: ExperimentConfig, seeds: tuple[int, ...]):
    """The meta-policy and CNP of the finished run in ``src``, whose config must be ``cfg``'s but
    for the evaluation- and logging-only fields and the physics engine
    -> ``(meta params [seeds], CNP models [seeds], meta-training history, CNP history)``.
    Raises ``RunFolderError`` where ``src`` is ``cfg.out`` or was trained otherwise, and
    ``FileFormatError`` where its ``config.json`` holds a field ``cfg`` does not know."""
    if Path(cfg.out).resolve() == src.resolve():
        raise RunFolderError("--reuse-training-from must name another folder than --out")
    saved_record = read_config_record(src / "config.json", cfg)
    try:  # a key that is neither a field nor a fact (a field renamed since) is refused here
        check_record_fields(saved_record)
    except FileFormatError as err:
        raise FileFormatError(f"{src / 'config.json'}: {err}") from None
    saved = training_fields(saved_record)
    wanted = training_fields(config_record(cfg))
    # a field the saved run did not record yet ran with that field's default; keys only the saved
    # record has are facts older versions wrote as settings (env.obs_dim, checked above)
    saved = {k: v for k, v in recorded_with_defaults(cfg, saved, wanted).items() if k in wanted}
    differing = training_differences(saved, wanted)
    if differing:
        raise RunFolderError(
            f"run {src} was trained with another config ({', '.join(differing)} "
            "differ); only eval.* and the physics engine may change"
        )
    return load_finished_checkpoints(src, cfg.env, cfg.norml, cfg.cnp, seeds, stage_chunks(cfg))
