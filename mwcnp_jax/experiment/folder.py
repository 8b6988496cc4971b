"""The run folder before the stages run: claimed (one writer), refused where it holds another
run, every stored piece checked before any work (:func:`preflight`), the config recorded."""

from __future__ import annotations

import logging
from pathlib import Path

from mwcnp_jax.checkpoint import read_checkpoint_meta
from mwcnp_jax.config import ExperimentConfig
from mwcnp_jax.data import check_meta
from mwcnp_jax.experiment.meta_train import dataset_expectations
from mwcnp_jax.experiment.record import (
    ENGINE_FIELDS,
    config_record,
    read_config_record,
    recorded_with_defaults,
    run_identity,
    training_differences,
    training_fields,
    without_engine,
)
from mwcnp_jax.experiment.stages import EVALUATION, TRAINING_STAGES, dataset_dir
from mwcnp_jax.experiment.state import checkpoint_meta
from mwcnp_jax.io import FileFormatError, atomic_write_json, read_json
from mwcnp_jax.run_folder import RunFolderError, RunFolderLock, claim_run_folder, clear_run

log = logging.getLogger("mwcnp_jax")


def _other_run(out: Path, piece: str, recorded: dict, identity: dict) -> RunFolderError:
    """The refusal of a stored ``piece`` of run folder ``out`` made under ``recorded``."""
    differing = training_differences(recorded, identity, may_differ=ENGINE_FIELDS)
    return RunFolderError(
        f"output folder {out}: {piece} was made under another config or seed "
        f"({', '.join(differing[:4])}{', ...' if len(differing) > 4 else ''} differ); "
        "pass --overwrite or use another --out"
    )


def preflight(out: Path, cfg: ExperimentConfig, seeds: tuple[int, ...]) -> None:
    """Check every file a resumed run will read before any work or write: checkpoints whole,
    with their metadata; the datasets' metadata; the evaluation batches' metadata. A damaged one
    is refused (``FileFormatError``), and so is one made under another config or seed than
    ``cfg``'s (:func:`~mwcnp_jax.experiment.record.run_identity`; ``RunFolderError``), naming it."""
    identity = run_identity(cfg)
    for stage in TRAINING_STAGES:
        path = stage.checkpoint_path(out)
        if path.exists():
            meta = checkpoint_meta(path, stage.chunks(cfg))
            if "run" in meta and meta["run"] != identity:  # versions before it wrote none
                raise _other_run(out, f"checkpoints/{path.name}", meta["run"], identity)
    for i, seed in enumerate(seeds):
        meta_path = dataset_dir(out, seeds, i) / "meta.json"
        if meta_path.exists():
            meta = read_json(meta_path, "dataset metadata")
            if isinstance(meta, dict) and "run" in meta and meta["run"] != identity:
                raise _other_run(out, str(meta_path.relative_to(out)), meta["run"], identity)
            check_meta(meta, meta_path.parent, **dataset_expectations(cfg.env, cfg.norml), seed=seed)
    for path in sorted((out / EVALUATION).glob("*.ckpt")):
        try:
            recorded = read_checkpoint_meta(path).get("identity")
        except FileFormatError:
            continue  # computed again (mwcnp_jax.experiment.evaluate)
        if isinstance(recorded, dict):
            stored = without_engine(training_fields(recorded))
            if stored != identity:
                raise _other_run(out, f"{EVALUATION}/{path.name}", stored, identity)


def prepare_run_folder(out: Path, cfg: ExperimentConfig, overwrite: bool) -> tuple[RunFolderLock, bool]:
    """Claim ``out`` (see ``mwcnp_jax.run_folder``) -> ``(the held lock, True when resuming a
    partial run of the same config)``. The caller releases the lock when the run ends."""
    lock = claim_run_folder(out)
    try:
        resuming = _reuse_run_folder(out, cfg, overwrite)
    except BaseException:
        lock.release()
        raise
    lock.record_holder()
    return lock, resuming


def _reuse_run_folder(out: Path, cfg: ExperimentConfig, overwrite: bool) -> bool:
    config_path = out / "config.json"
    if (out / "results.json").exists() and not overwrite:
        raise RunFolderError(
            f"output folder {out} already holds a finished run; pass --overwrite to replace it"
        )
    if overwrite:
        clear_run(out)
    resuming = config_path.exists()
    record = config_record(cfg)
    settings_changed = False
    if resuming:
        saved = read_config_record(config_path, cfg)
        # its checkpoints continue only where everything trained is the same, the engine included
        differing = training_differences(
            recorded_with_defaults(cfg, training_fields(saved), training_fields(record)),
            training_fields(record),
            may_differ=(),
        )
        if differing:
            raise RunFolderError(
                f"output folder {out} holds a partial run with another config ({', '.join(differing)} "
                "differ); use another --out or pass --overwrite"
            )
        # a partial run may resume with other evaluation or logging settings (a smaller
        # eval.tasks_per_batch where the evaluation ran out of memory); evaluation batches it
        # stored under other settings are computed again (the store's batch keys)
        settings_changed = saved != record
    # with or without config.json (an --overwrite interrupted): every stored piece is this config's
    preflight(out, cfg, cfg.seed_list)
    try:
        (out / "logs").mkdir(parents=True, exist_ok=True)
        probe = out / ".write_probe"
        probe.write_text("ok")
        probe.unlink()
    except OSError as err:
        raise RunFolderError(f"output folder {out} is not writable ({err.strerror})") from None
    if not resuming or settings_changed:
        atomic_write_json(config_path, record)
    return resuming


def setup_logging(out: Path) -> None:
    """Send the ``mwcnp_jax`` logger's records (INFO and up) to ``out/logs/run.log`` only."""
    log.setLevel(logging.INFO)
    for handler in list(log.handlers):
        log.removeHandler(handler)
        handler.close()
    file_handler = logging.FileHandler(out / "logs" / "run.log")
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    log.addHandler(file_handler)
    log.propagate = False
