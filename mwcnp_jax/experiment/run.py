"""The whole protocol in a run folder, resumable: meta-train -> dataset -> CNP -> evaluate ->
results (the folder's layout: :mod:`mwcnp_jax.experiment.stages`).

    result = run_experiment(cfg)          # RunResult: status, the results record, message

Every training stage is a Python loop over jitted ``lax.scan`` chunks with a progress bar, and
saves its checkpoint after each chunk; a run started again with the same command resumes there.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np

from mwcnp_jax import methods, provenance, report
from mwcnp_jax.config import ExperimentConfig, ExperimentSpec
from mwcnp_jax.experiment.chunks import NumericalFaultError
from mwcnp_jax.experiment.cnp_train import cnp_stage
from mwcnp_jax.experiment.evaluate import evaluate
from mwcnp_jax.experiment.folder import prepare_run_folder, setup_logging
from mwcnp_jax.experiment.meta_train import meta_train_stage, physics_backend
from mwcnp_jax.experiment.record import evaluation_identity, run_identity
from mwcnp_jax.experiment.stages import EVALUATION, Stage
from mwcnp_jax.experiment.status import RunResult, RunStatus
from mwcnp_jax.experiment.store import EvaluationStore, models_digest
from mwcnp_jax.experiment.trained import load_trained
from mwcnp_jax.io import atomic_write_json, atomic_write_text
from mwcnp_jax.progress import RunProgress
from mwcnp_jax.run_folder import check_output_path
from mwcnp_jax.sharding import available_devices, batch_mesh, check_precision

log = logging.getLogger("mwcnp_jax")


class PhysicsDivergedError(NumericalFaultError):
    """Too many real steps had diverging physics for the results to mean anything."""


def check_physics(physics: dict, max_fraction: float, out: Path) -> None:
    """Raise :class:`PhysicsDivergedError` when a stage's share of diverged steps (``physics``:
    the ``results.json`` entry) exceeds ``max_fraction``; otherwise log any divergence."""
    for stage, counts in physics.items():
        if not counts or not counts["diverged"]:
            continue
        text = f"{counts['diverged']} of {counts['steps']} real {stage.replace('_', '-')} steps"
        if counts["fraction"] > max_fraction:
            raise PhysicsDivergedError(
                f"physics diverged in {text} ({100 * counts['fraction']:.2g}%, more than "
                f"max_diverged_fraction {max_fraction:g}); the rows are flagged in {out / 'results.md'}"
            )
        log.warning("physics diverged in %s (within max_diverged_fraction)", text)


def evaluation_estimate(cfg: ExperimentConfig, meta_jsonl: Path) -> float | None:
    """Seconds the evaluation should take: its real rollouts (per target task, evaluation seed and
    setting: the adaptation rollouts and every method's evaluation rollouts) at meta-training's
    median rate (both phases' rollouts per chunk over the chunk's seconds); None untimed."""
    if not meta_jsonl.exists():
        return None
    chunk_seconds = [json.loads(line).get("seconds") for line in meta_jsonl.read_text().splitlines()]
    chunk_seconds = [s for s in chunk_seconds if s is not None]
    if not chunk_seconds:
        return None
    norml, evaluation = cfg.norml, cfg.eval
    meta_rollouts = 2 * norml.tasks_per_iteration * norml.rollouts_per_task * cfg.meta_chunk_iterations
    eval_rollouts = (
        len(cfg.env.target_task_ids)
        * evaluation.n_seeds
        * len(cfg.spec.settings)
        * (evaluation.n_adaptation_rollouts + len(methods.METHODS) * evaluation.n_eval_rollouts)
    )
    return eval_rollouts / meta_rollouts * float(np.median(chunk_seconds))


def run_experiment(cfg: ExperimentConfig, command: str | None = None) -> RunResult:
    """Run (or resume) the whole protocol for ``cfg`` in ``cfg.out`` -> its :class:`RunResult`:
    ``FINISHED`` with the results record (also written to ``results.json``), or ``SHARE_STORED``
    where ``cfg.eval_share`` asked for one share of the evaluation and the others are missing.

    The record's ``provenance`` names ``command`` (default: this process's command line), the
    source commit, the package versions and the devices.

    Seeds ``cfg.seed_list`` train together (vmapped); with several devices the task axes are
    sharded over all of them. With ``cfg.reuse_training_from`` set the training stages do not
    run: the meta-policy and CNP of that finished run are evaluated under ``cfg.eval``.
    """
    check_precision()
    devices = available_devices()  # before anything is written: a missing backend writes nothing
    out = Path(cfg.out)
    check_output_path(out)
    seeds = cfg.seed_list
    seconds = {}
    start = time.perf_counter()
    trained = None
    if cfg.reuse_training_from is not None:  # before the run folder is made: a refusal writes nothing
        trained = load_trained(Path(cfg.reuse_training_from), cfg, seeds)
        seconds["load_trained"] = time.perf_counter() - start
    lock, resuming = prepare_run_folder(out, cfg, cfg.overwrite)  # checks every stored piece
    with lock:
        return _run_stages(
            cfg, cfg.spec, out, seeds, devices, resuming, trained, seconds, provenance.provenance(command)
        )


def _train(cfg: ExperimentConfig, out: Path, seeds: tuple[int, ...], mesh, seconds: dict):
    """The training stages in run folder ``out`` -> ``(meta params, CNP models, meta-training
    history, CNP history)``, their seconds joining ``seconds``."""
    progress = RunProgress(tuple(stage.label for stage in Stage))
    start = time.perf_counter()
    meta_params, meta_history = meta_train_stage(
        cfg.env,
        cfg.norml,
        out,
        seeds,
        cfg.meta_chunk_iterations,
        cfg.diagnostics_every,
        mesh,
        progress,
        run_identity(cfg),
    )
    seconds["meta_train"] = time.perf_counter() - start
    estimate = evaluation_estimate(cfg, Stage.META_TRAIN.log_path(out))
    progress.set_estimate(Stage.EVALUATE.label, estimate)
    start = time.perf_counter()
    cnp_model, cnp_history = cnp_stage(
        cfg.env, cfg.norml, cfg.cnp, out, seeds, mesh, progress, run_identity(cfg)
    )
    seconds["cnp_train"] = time.perf_counter() - start
    return meta_params, cnp_model, meta_history, cnp_history


def _run_stages(
    cfg: ExperimentConfig,
    spec: ExperimentSpec,
    out: Path,
    seeds: tuple[int, ...],
    devices: list,
    resuming: bool,
    trained,
    seconds: dict,
    origin: dict,
) -> RunResult:
    """The stages of ``run_experiment`` in the claimed run folder ``out``; ``trained``: the
    reused ``(meta params, CNP models, meta-training history, CNP history)`` of an
    evaluation-only run, else None; ``origin``: the record's provenance."""
    setup_logging(out)
    log.info("%s run in %s (%s)", cfg.env.name, out, "resuming" if resuming else "new")
    mesh = batch_mesh()
    log.info(
        "seeds %s on %d device(s): %s; physics: %s", seeds, len(devices), devices, physics_backend(cfg.env)
    )
    if trained is not None:
        meta_params, cnp_model, meta_history, cnp_history = trained
        log.info("evaluating the meta-policy and CNP trained in %s", cfg.reuse_training_from)
    else:
        meta_params, cnp_model, meta_history, cnp_history = _train(cfg, out, seeds, mesh, seconds)
    start = time.perf_counter()
    store = EvaluationStore(out / EVALUATION, evaluation_identity(cfg))
    evaluation = evaluate(
        cfg.env,
        cfg.norml,
        cfg.cnp,
        cfg.eval,
        meta_params,
        cnp_model,
        spec.settings,
        seeds,
        mesh,
        keep_rollouts=report.needs_rollouts(spec.figures),
        store=store,
        share=cfg.eval_share,
    )
    if evaluation.status is not RunStatus.FINISHED:
        log.info("stopped: %s", evaluation.message)
        return RunResult(evaluation.status, None, evaluation.message)
    evaluations = evaluation.evaluations
    seconds["evaluate"] = time.perf_counter() - start
    batches_computed = store.computed(models_digest(meta_params, cnp_model))
    seconds["evaluate_batches"] = sum(c["seconds"] for c in batches_computed)  # across resumes
    start = time.perf_counter()
    record = report.results_record(cfg.env, spec, evaluations, cnp_history, meta_history)
    report.write_figures(cfg.env, spec, evaluations, record, out / "figures")
    report.learning_curve(meta_history, cfg.env.name, out / "figures")
    seconds["report"] = time.perf_counter() - start
    record["stage_seconds"] = seconds
    record["provenance"] = {
        **origin,
        "chunk_sources": provenance.sources(meta_history, cnp_history),
        "evaluation_sources": provenance.distinct(
            [{"git": c["git"], "device": c["device"]} for c in batches_computed]
        ),
    }
    record["device_memory"] = provenance.device_memory()
    record["physics_backend"] = physics_backend(cfg.env)  # of the evaluation; meta-train's per chunk
    atomic_write_text(out / "results.md", report.markdown_table(record, spec))
    atomic_write_json(out / "results.json", record)
    shutil.rmtree(store.folder, ignore_errors=True)  # the finished evaluation's batches are in the record
    log.info("done: %s", json.dumps(seconds))
    check_physics(record["physics"], cfg.max_diverged_fraction, out)
    return RunResult(RunStatus.FINISHED, record)
