"""The experiment protocol, stage by stage, resumable: meta-train -> dataset -> CNP -> evaluate.

``run_experiment(cfg)`` writes into ``cfg.out``::

    config.json            the resolved configuration
    logs/run.log           human-readable log;  logs/meta_train.jsonl, logs/cnp.jsonl  metrics
    dataset/               the offline dataset (see mwcnp_jax.data)
    checkpoints/           meta.ckpt, cnp.ckpt (latest of each stage, with its progress)
                           (dataset and checkpoints are not written by an evaluation-only run,
                           ``reuse_training_from``)
    evaluation/            the evaluation's finished task batches, one checkpoint each (removed
                           when results.json is written)
    results.json           the results contract;  results.md  the table beside the paper
    figures/*.png          the figures

Every long stage is a Python loop over jitted ``lax.scan`` chunks with a progress bar, and saves
its checkpoint after each chunk; a run started again with the same command resumes from there.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import shutil
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization
from tqdm.auto import tqdm

from mwcnp_jax import methods, provenance, report
from mwcnp_jax.adapt import EvalConfig, Evaluator, TaskEvaluation
from mwcnp_jax.checkpoint import load_checkpoint, read_checkpoint_meta, read_checkpoint_tree, save_checkpoint
from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer, fit_normalizer, to_device_dataset
from mwcnp_jax.config import ExperimentConfig, ExperimentSpec, Setting, Stage
from mwcnp_jax.data import DatasetWriter, check_meta, load_dataset
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.errors import MwcnpError
from mwcnp_jax.io import FileFormatError, atomic_write_json, atomic_write_text, read_json, sha256_bytes
from mwcnp_jax.memory import GIB, available_bytes, check_memory, is_out_of_memory, needed_bytes
from mwcnp_jax.norml import MetaTrainer, NormlConfig
from mwcnp_jax.progress import RunProgress
from mwcnp_jax.rollout import stack_trees
from mwcnp_jax.run_folder import RunFolderError, RunFolderLock, check_output_path, claim_run_folder, clear_run
from mwcnp_jax.runs import check_record_fields
from mwcnp_jax.schemas import config_schema, read_checked
from mwcnp_jax.sharding import available_devices, batch_mesh, check_precision, to_host
from mwcnp_jax.stage_state import (
    checkpoint_meta,
    fold_all,
    initial_cnp_state,
    initial_meta_state,
    load_finished_checkpoints,
    seed_keys,
    seed_map,
    stage_chunks,
)

log = logging.getLogger("mwcnp_jax")


class EvaluationShareStored(MwcnpError):
    """This process's share of the evaluation (``eval_share``) is stored; other shares' batches
    are missing, so the run stops here, unfinished by design."""


class NumericalFaultError(MwcnpError, RuntimeError):
    """Training produced non-finite updates; the last good checkpoint is kept."""


def _check_skipped(stage: str, metrics: dict, chunk: int) -> None:
    """``metrics``: one chunk's host metrics, with an ``update_skipped`` flag per update."""
    skipped = int(np.sum(metrics["update_skipped"]))
    total = int(np.size(metrics["update_skipped"]))
    if skipped:
        log.warning(
            "%s chunk %d: %d of %d updates skipped for non-finite gradients", stage, chunk, skipped, total
        )
    if skipped * 2 > total:
        raise NumericalFaultError(
            f"{stage}: {skipped} of {total} updates in chunk {chunk} had non-finite gradients; "
            "stopped, keeping the last good checkpoint"
        )


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_jsonable(x) for x in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


# not part of a run's identity (spec: fixed by the experiment; eval_share: which process computes what)
VOLATILE_FIELDS = ("out", "overwrite", "spec", "eval_share")


def config_record(cfg: ExperimentConfig) -> dict:
    """What ``config.json`` holds: ``cfg`` but for its volatile fields, with the environment's
    name (a fixed fact of its class, not a field) first in its section."""
    record = _jsonable(cfg)
    for volatile in VOLATILE_FIELDS:
        record.pop(volatile, None)
    record["env"] = {"name": cfg.env.name, **record["env"]}
    return record


def read_config_record(path: Path, cfg: ExperimentConfig) -> dict:
    """A run's ``config.json``, checked against the schema of ``cfg``'s config type."""
    schema = config_schema(type(cfg), skip=VOLATILE_FIELDS, field_types={"env": type(cfg.env)})
    return read_checked(path, "run config", schema)


def dataset_expectations(env: Environment, norml_cfg: NormlConfig) -> dict:
    """The metadata a run's dataset must have (keys as in ``meta.json``; ``env`` for the name)."""
    return {
        "env": env.name,
        "obs_dim": env.obs_dim,
        "act_dim": env.act_dim,
        "horizon": env.horizon,
        "rollouts_per_batch": norml_cfg.logged_rollouts_per_batch,
        "log_every_iterations": norml_cfg.log_every_iterations,
        "storage_dtype": norml_cfg.log_dtype,
    }


def run_identity(cfg: ExperimentConfig) -> dict:
    """What a run's checkpoints, datasets and evaluation batches are made under, recorded in
    each (``"run"``; an evaluation batch's ``identity`` holds it): the training fields of its
    config record (:func:`_training_fields`), the seeds included, but for the physics engine."""
    return {k: v for k, v in _training_fields(config_record(cfg)).items() if k not in ENGINE_FIELDS}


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
    ``cfg``'s (:func:`run_identity`; ``RunFolderError``), naming it."""
    identity = run_identity(cfg)
    for name, n_chunks in stage_chunks(cfg).items():
        path = out / "checkpoints" / name
        if path.exists():
            meta = checkpoint_meta(path, n_chunks)
            if "run" in meta and meta["run"] != identity:  # versions before it wrote none
                raise _other_run(out, f"checkpoints/{name}", meta["run"], identity)
    for i, seed in enumerate(seeds):
        meta_path = dataset_dir(out, seeds, i) / "meta.json"
        if meta_path.exists():
            meta = read_json(meta_path, "dataset metadata")
            if isinstance(meta, dict) and "run" in meta and meta["run"] != identity:
                raise _other_run(out, str(meta_path.relative_to(out)), meta["run"], identity)
            check_meta(meta, meta_path.parent, **dataset_expectations(cfg.env, cfg.norml), seed=seed)
    for path in sorted((out / "evaluation").glob("*.ckpt")):
        try:
            recorded = read_checkpoint_meta(path).get("identity")
        except FileFormatError:
            continue  # computed again (evaluate_stage)
        if isinstance(recorded, dict):
            stored = {k: v for k, v in _training_fields(recorded).items() if k not in ENGINE_FIELDS}
            if stored != identity:
                raise _other_run(out, f"evaluation/{path.name}", stored, identity)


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
            recorded_with_defaults(cfg, _training_fields(saved), _training_fields(record)),
            _training_fields(record),
            may_differ=(),
        )
        if differing:
            raise RunFolderError(
                f"output folder {out} holds a partial run with another config ({', '.join(differing)} "
                "differ); use another --out or pass --overwrite"
            )
        # a partial run may resume with other evaluation or logging settings (a smaller
        # eval.tasks_per_batch where the evaluation ran out of memory); evaluation batches it
        # stored under other settings are computed again (evaluate_stage's batch identity)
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


def _setup_logging(out: Path) -> None:
    log.setLevel(logging.INFO)
    for handler in list(log.handlers):
        log.removeHandler(handler)
        handler.close()
    file_handler = logging.FileHandler(out / "logs" / "run.log")
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    log.addHandler(file_handler)
    log.propagate = False


def _write_jsonl(path: Path, rows: list[dict]) -> None:
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def _chunk_summary(metrics: dict, chunk: int) -> dict:
    """Host metrics of one chunk -> their means (sums for flags and integer counts)."""
    row: dict[str, float] = {"chunk": chunk}
    for name, values in metrics.items():
        values = np.asarray(values)
        counted = values.dtype == bool or np.issubdtype(values.dtype, np.integer)
        row[name] = int(values.sum()) if counted else float(values.mean())
    return row


def diagnostics_rows(
    metrics: dict, seeds: tuple[int, ...], first_iteration: int, every: int, last_iteration: int
) -> list[dict]:
    """One chunk's per-iteration host metrics (leaves ``[seeds, iterations]``, the diagnostics
    flattened in) -> a row ``{iteration, seed, ...}`` for every seed at every iteration that is a
    multiple of ``every`` or is ``last_iteration``."""
    n_iterations = np.shape(metrics["pre_update_return"])[1]
    rows = []
    for offset in range(n_iterations):
        iteration = first_iteration + offset
        if iteration % every and iteration != last_iteration:
            continue
        for i, seed in enumerate(seeds):
            row: dict[str, int | float | bool] = {"iteration": iteration, "seed": seed}
            for name, values in metrics.items():
                value = np.asarray(values)[i, offset]
                row[name] = bool(value) if value.dtype == bool else float(value)
            rows.append(row)
    return rows


def dataset_dir(out: Path, seeds: tuple[int, ...], index: int) -> Path:
    """``out/dataset`` for a single-seed run, ``out/dataset/seed_<seed>`` for each of several."""
    return out / "dataset" if len(seeds) == 1 else out / "dataset" / f"seed_{seeds[index]}"


def _resume(ckpt_path: Path, state, n_chunks: int, stage: str):
    """A stage's checkpoint restored into ``state``'s structure, if it exists
    -> ``(state, chunks done, history)``."""
    if not ckpt_path.exists():
        return state, 0, []
    meta = checkpoint_meta(ckpt_path, n_chunks)
    state, _ = load_checkpoint(ckpt_path, state)
    log.info("%s: resuming after chunk %d of %d", stage, meta["chunks_done"], n_chunks)
    return state, meta["chunks_done"], meta["history"]


def _run_chunks(
    stage: str,
    ckpt_path: Path,
    jsonl_path: Path,
    state,
    history: list[dict],
    chunks: range,
    units_per_chunk: int,
    unit: str,
    run_chunk,
    postfix,
    progress: RunProgress | None = None,
    identity: dict | None = None,
):
    """Run a stage's remaining ``chunks`` under one progress bar -> the last state.

    ``run_chunk(state, chunk) -> (state, host_state, rows)``; after each chunk ``rows`` (the
    chunk's summary first, given the chunk's wall time as ``seconds``) join ``history``, the
    checkpoint (``host_state`` with the progress) and the jsonl log are rewritten, and
    ``progress`` prints the chunk's line with the time left. ``postfix(rows[0])`` is the bar's
    postfix dict. The summary row also records the source's git state (``git``) and the device
    kind (``device``) of that chunk. ``identity``, where given, joins the checkpoint's
    metadata as ``"run"``.
    """
    n_chunks = chunks.stop
    progress = progress or RunProgress((stage,))
    with tqdm(
        total=n_chunks * units_per_chunk,
        initial=chunks.start * units_per_chunk,
        desc=stage,
        unit=unit,
        dynamic_ncols=True,
    ) as bar:  # closed on an error too
        for chunk in chunks:
            start = time.perf_counter()
            state, host_state, rows = run_chunk(state, chunk)
            rows[0]["seconds"] = time.perf_counter() - start
            # A resumed run's chunks may come from other sources or machines.
            rows[0]["git"] = provenance.git_commit()
            rows[0]["device"] = provenance.devices()["device_kind"]
            history.extend(rows)
            meta = {"chunks_done": chunk + 1, "history": history}
            save_checkpoint(ckpt_path, host_state, meta if identity is None else {**meta, "run": identity})
            _write_jsonl(jsonl_path, history)
            log.info("%s chunk %d: %s", stage, chunk, rows[0])
            bar.update(units_per_chunk)
            bar.set_postfix(postfix(rows[0]))
            progress.chunk_done(
                stage,
                chunk + 1,
                n_chunks,
                units_per_chunk,
                unit,
                [r["seconds"] for r in history if "seconds" in r],
            )
    progress.stage_done(stage)
    return state


def meta_train_stage(
    env: Environment,
    norml_cfg: NormlConfig,
    out: Path,
    seeds: tuple[int, ...],
    chunk_iterations: int,
    diagnostics_every: int,
    mesh=None,
    progress: RunProgress | None = None,
    identity: dict | None = None,
):
    """Meta-train one NoRML agent per seed, logging every task batch to its dataset.

    ``identity`` (:func:`run_identity`), where given, is recorded as ``"run"`` in the checkpoint's
    metadata and in each new dataset's ``meta.json``.

    The history (``logs/meta_train.jsonl``) holds a summary row per chunk (``{chunk, ...}``) and
    the per-iteration metrics and diagnostics (:mod:`mwcnp_jax.diagnostics`) of every seed every
    ``diagnostics_every`` iterations (``{iteration, seed, ...}``).
    -> ``(meta params with a leading [seeds] axis, history)``.
    """
    n_seeds = len(seeds)
    trainer = MetaTrainer(env, norml_cfg, mesh)
    root_keys = seed_keys(seeds, Stage.META_TRAIN)
    n_chunks = norml_cfg.n_iterations // chunk_iterations
    ckpt_path = out / "checkpoints" / "meta.ckpt"
    initial = initial_meta_state(trainer, seeds)
    state, done_chunks, history = _resume(ckpt_path, initial, n_chunks, "meta-train")
    writers = [
        DatasetWriter(
            dataset_dir(out, seeds, i),
            env_name=env.name,
            obs_dim=env.obs_dim,
            act_dim=env.act_dim,
            horizon=env.horizon,
            rollouts_per_batch=norml_cfg.logged_rollouts_per_batch,
            seed=seed,
            log_every_iterations=norml_cfg.log_every_iterations,
            storage_dtype=norml_cfg.log_dtype,
            extra_meta=None if identity is None else {"run": identity},
        )
        for i, seed in enumerate(seeds)
    ]
    if done_chunks == n_chunks and all(w.meta.get("complete") for w in writers):
        return state.params, history
    for writer in writers:
        writer.truncate(done_chunks * chunk_iterations)
    every = norml_cfg.log_every_iterations
    stride = min(every, chunk_iterations)  # every divides chunk_iterations or is a multiple of it

    def run_and_subsample(state, key, initial_policy):
        state, metrics, batch_log = trainer.run(state, key, chunk_iterations, initial_policy)
        return state, metrics, jax.tree_util.tree_map(lambda x: x[stride - 1 :: stride], batch_log)

    run = jax.jit(seed_map(run_and_subsample, n_seeds))
    check_memory(
        run,
        (state, fold_all(root_keys, done_chunks + 1), initial.params.policy),
        f"a meta-train chunk ({chunk_iterations} iterations x {norml_cfg.tasks_per_iteration} tasks x "
        f"{norml_cfg.rollouts_per_task} rollouts x {n_seeds} seeds)",
        "lower norml.tasks_per_iteration, norml.rollouts_per_task, --seeds or --meta-chunk-iterations",
    )
    descriptor_table = np.asarray(env.describe_tasks(env.task_params(jnp.arange(env.n_tasks))), np.float32)

    def run_chunk(state, chunk):
        state, metrics, batch_log = run(state, fold_all(root_keys, chunk + 1), initial.params.policy)
        # log leaves [seeds, chunk_iterations // stride, tasks, ...]
        metrics, batch_log, host_state = to_host((metrics, batch_log, state))
        _check_skipped("meta-train", metrics, chunk)
        iterations = chunk * chunk_iterations + np.arange(stride - 1, chunk_iterations, stride)
        logged = (iterations + 1) % every == 0
        if logged.any():
            for i, writer in enumerate(writers):
                seed_log = jax.tree_util.tree_map(lambda x, i=i: x[i][logged], batch_log)
                _append_log(writer, descriptor_table, seed_log, iterations[logged])
        diagnostics = metrics.pop("diagnostics")
        rows = diagnostics_rows(
            {**metrics, **diagnostics},
            seeds,
            chunk * chunk_iterations,
            diagnostics_every,
            norml_cfg.n_iterations - 1,
        )
        summary = {**_chunk_summary(metrics, chunk), "physics_backend": physics_backend(env)}
        return state, host_state, [summary, *rows]

    state = _run_chunks(
        "meta-train",
        ckpt_path,
        out / "logs" / "meta_train.jsonl",
        state,
        history,
        range(done_chunks, n_chunks),
        chunk_iterations,
        "it",
        run_chunk,
        lambda row: {"post": f"{row['post_update_return']:.2f}"},
        progress,
        identity,
    )
    for writer in writers:
        writer.finish()
    return state.params, history


def physics_backend(env: Environment) -> str | None:
    """The physics engine ``env`` steps with (the Walker's ``backend`` with "auto" resolved on
    this machine); None for an environment with a single engine."""
    return getattr(env, "resolved_backend", None)


def _append_log(
    writer: DatasetWriter, descriptor_table: np.ndarray, batch_log, iterations: np.ndarray
) -> None:
    """One chunk's logged TaskBatchLog ``[logged iterations, tasks, ...]`` -> one dataset shard;
    ``iterations [logged iterations]`` are their meta-iteration numbers, ``descriptor_table
    [n_tasks]`` is ``env.describe_tasks`` of every task id."""
    n_tasks = batch_log.task_id.shape[1]
    flat = lambda x: x.reshape(-1, *x.shape[2:])
    task_ids = flat(batch_log.task_id).astype(np.int32)
    descriptors = descriptor_table[task_ids]
    iterations = np.repeat(iterations, n_tasks)
    writer.append(
        obs=flat(batch_log.obs),
        action=flat(batch_log.action),
        next_obs=flat(batch_log.next_obs),
        mask=flat(batch_log.mask),
        done=flat(batch_log.done),
        task_id=task_ids,
        iteration=iterations.astype(np.int32),
        task_descriptor=descriptors,
    )


def _load_cnp_data(env: Environment, norml_cfg: NormlConfig, cnp_cfg: CNPConfig, root: Path):
    """A dataset folder, refused unless logged as ``norml_cfg`` says
    -> (normaliser, training DeviceDataset, validation DeviceDataset)."""
    expected = dataset_expectations(env, norml_cfg)
    dataset = load_dataset(root, env_name=expected.pop("env"), **expected)
    train_set, val_set = dataset.split(cnp_cfg.validation_fraction)
    normalizer = fit_normalizer(train_set.obs, train_set.action, train_set.next_obs, train_set.mask)
    device = lambda d: to_device_dataset(d.obs, d.action, d.next_obs, d.mask, d.done)
    return normalizer, device(train_set), device(val_set)


def cnp_stage(
    env: Environment,
    norml_cfg: NormlConfig,
    cnp_cfg: CNPConfig,
    out: Path,
    seeds: tuple[int, ...],
    mesh=None,
    progress: RunProgress | None = None,
    identity: dict | None = None,
):
    """Train one CNP per seed offline from that seed's dataset (logged as ``norml_cfg`` says)
    -> CNP models ``[seeds]``; ``identity`` as in :func:`meta_train_stage`."""
    n_seeds = len(seeds)
    normalizers, train_data, val_data = map(
        stack_trees,
        zip(
            *(_load_cnp_data(env, norml_cfg, cnp_cfg, dataset_dir(out, seeds, i)) for i in range(n_seeds)),
            strict=True,
        ),
    )
    trainer = CNPTrainer(CNP(env.obs_dim, env.act_dim, cnp_cfg), mesh)
    root_keys = seed_keys(seeds, Stage.CNP_TRAIN)
    ckpt_path = out / "checkpoints" / "cnp.ckpt"
    n_chunks = cnp_cfg.n_steps // cnp_cfg.steps_per_chunk
    state, done_chunks, history = _resume(
        ckpt_path, initial_cnp_state(trainer, seeds, normalizers), n_chunks, "cnp"
    )
    run = jax.jit(seed_map(lambda s, k, d: trainer.run(s, k, d, cnp_cfg.steps_per_chunk), n_seeds))
    if done_chunks < n_chunks:
        check_memory(
            run,
            (state, fold_all(root_keys, done_chunks + 1), train_data),
            f"a CNP chunk ({cnp_cfg.steps_per_chunk} steps x {cnp_cfg.batch_tasks} task batches x "
            f"{n_seeds} seeds, with the dataset on the device)",
            "lower cnp.batch_tasks, cnp.steps_per_chunk or --seeds",
        )
    validate = jax.jit(seed_map(trainer.validation_losses, n_seeds))
    val_keys = fold_all(root_keys, 10**6)

    def validation_row(model) -> dict:
        nll, bce = to_host(validate(model, val_keys, val_data))
        return {"validation_nll": float(np.mean(nll)), "validation_termination_bce": float(np.mean(bce))}

    def run_chunk(state, chunk):
        state, metrics = run(state, fold_all(root_keys, chunk + 1), train_data)
        metrics, host_state = to_host((metrics, state))
        _check_skipped("cnp", metrics, chunk)
        row = _chunk_summary(metrics, chunk)
        row.update(step=int(np.max(host_state.step)), **validation_row(state.model))
        return state, host_state, [row]

    if not history:
        history.append({"step": 0, **validation_row(state.model)})
    state = _run_chunks(
        "cnp",
        ckpt_path,
        out / "logs" / "cnp.jsonl",
        state,
        history,
        range(done_chunks, n_chunks),
        cnp_cfg.steps_per_chunk,
        "step",
        run_chunk,
        lambda row: {"val_nll": f"{row['validation_nll']:.3f}"},
        progress,
        identity,
    )
    return state.model, history


def evaluate_stage(
    env: Environment,
    norml_cfg: NormlConfig,
    cnp_cfg: CNPConfig,
    eval_cfg: EvalConfig,
    meta_params,
    cnp_model,
    settings: tuple[Setting, ...],
    seeds: tuple[int, ...],
    mesh=None,
    keep_rollouts: bool = True,
    store: Path | None = None,
    identity: dict | None = None,
    share: tuple[int, int] = (0, 1),
) -> dict[str, TaskEvaluation]:
    """Adapt and evaluate on the target tasks for every setting and seed, in batches of at most
    ``eval_cfg.tasks_per_batch`` target tasks: fewer where a batch of that size would not fit
    the device's free memory (:func:`fitting_batch_size`, from the compiled program's memory
    analysis), and fewer again when a batch runs out of device memory (XLA's
    ``RESOURCE_EXHAUSTED``, :func:`smaller_batch_size`): the stage starts over at the smaller
    size, loading the stored batches whose tasks and size it plans again, computing the others.

    -> ``{setting: TaskEvaluation}`` with leaves ``[seeds, tasks, eval_seeds, ...]``; without
    ``keep_rollouts`` its rollouts (``real``, ``imagined``, ``evaluated``) are ``None``, and only
    the returns, episode lengths and physics counts leave the device.

    With ``store`` (a folder) every finished batch is saved there as a checkpoint whose metadata
    names what computed it (:func:`batch_identity`: ``identity``, e.g. the run's config, the
    batch and a digest of the trained models). Run again, the stage loads each batch whose saved
    metadata match and computes the others, so an interrupted evaluation loses one batch at most.

    ``share = (K, N)`` computes only the batches whose index (settings x batches, in order) is K
    modulo N; where another share's batch is not stored, :class:`EvaluationShareStored` is raised
    once this share's are.
    """
    n_tasks, multiple = len(env.target_task_ids), 1 if mesh is None else mesh.size
    keys = seed_keys(seeds, Stage.EVALUATE)
    evaluate = batch_evaluator(env, norml_cfg, cnp_cfg, eval_cfg, len(seeds), mesh, keep_rollouts)
    per_batch = fitting_batch_size(
        evaluate, (meta_params, cnp_model, keys), n_tasks, eval_cfg.tasks_per_batch, multiple
    )
    while True:
        log.info("evaluation: %d of %d target tasks per call", task_batches(n_tasks, per_batch)[0], n_tasks)
        try:
            return _evaluate_in_batches(
                env, evaluate, per_batch, meta_params, cnp_model, keys, settings, mesh, store, identity, share
            )
        except jax.errors.JaxRuntimeError as err:
            smaller = smaller_batch_size(n_tasks, per_batch)
            if not is_out_of_memory(err) or smaller is None:
                raise
            log.warning(
                "evaluation ran out of device memory at %d tasks per call; %d next", per_batch, smaller
            )
            per_batch = smaller


def batch_size_candidates(n_tasks: int, per_batch: int) -> list[int]:
    """Tasks per evaluation call to try, largest first: ``per_batch`` (0: all ``n_tasks``), then
    for each count of batches from the one it makes the smallest even size, where smaller (100
    tasks from 25: 25, 20, 17, 15, 13, 12, 10, 9, ..., 1; 30 from 25: 25, 15, 10, ...)."""
    first = n_tasks if per_batch <= 0 else min(per_batch, n_tasks)
    sizes = [first]
    for n_batches in range(-(-n_tasks // first), n_tasks + 1):
        size = -(-n_tasks // n_batches)
        if size < sizes[-1]:
            sizes.append(size)
    return sizes


def smaller_batch_size(n_tasks: int, per_batch: int) -> int | None:
    """The next size below ``per_batch`` among :func:`batch_size_candidates` after an
    out-of-memory error, about half (at least one smaller), or None at 1."""
    first, *smaller = batch_size_candidates(n_tasks, per_batch)
    if not smaller:
        return None
    return next((size for size in smaller if size <= first // 2), smaller[-1])


def fitting_batch_size(evaluate, models: tuple, n_tasks: int, per_batch: int, multiple: int = 1) -> int:
    """The largest of :func:`batch_size_candidates` whose compiled :func:`batch_evaluator` call
    (``models``: its first three arguments) fits the free memory (:mod:`mwcnp_jax.memory`, with a
    tenth kept free), each size after the first chosen from the last estimate scaled to the batch;
    ``per_batch``'s size (0: all tasks) where free memory is not known. The compiles are the ones
    the calls would do (jit's cache serves them)."""
    candidates = batch_size_candidates(n_tasks, per_batch)
    devices = jax.devices()
    free = available_bytes(devices)
    if free is None:
        return per_batch
    budget = 0.9 * free
    i = 0
    while True:
        size = task_batches(n_tasks, candidates[i], multiple)[0]
        compiled = evaluate.lower(*models, 0, jnp.zeros(size, jnp.int32), 0).compile()
        needed = needed_bytes(compiled, devices)
        if needed <= budget or i == len(candidates) - 1:
            if needed > budget:
                log.warning(
                    "evaluation: 1 task per call needs about %.2f GiB, %.2f GiB free",
                    needed / GIB,
                    free / GIB,
                )
            return candidates[i] if i else per_batch
        scaled = [
            j for j in range(i + 1, len(candidates)) if needed * candidates[j] / candidates[i] <= budget
        ]
        i = scaled[0] if scaled else len(candidates) - 1


def _evaluate_in_batches(
    env: Environment,
    evaluate,
    per_batch: int,
    meta_params,
    cnp_model,
    keys: jax.Array,
    settings: tuple[Setting, ...],
    mesh,
    store: Path | None,
    identity: dict | None,
    share: tuple[int, int],
) -> dict[str, TaskEvaluation]:
    """:func:`evaluate_stage` in batches of ``per_batch`` target tasks (0: all) with the jitted
    ``evaluate`` of :func:`batch_evaluator`."""
    target_ids = np.asarray(env.target_task_ids)
    size, batches = task_batches(len(target_ids), per_batch, 1 if mesh is None else mesh.size)

    output_shapes = functools.cache(lambda: batch_output_shapes(evaluate, meta_params, cnp_model, keys, size))

    part_of, n_shares = share
    if n_shares > 1 and store is None:
        raise ValueError("an evaluation split into shares needs a store for its batches")
    models = models_digest(meta_params, cnp_model) if store is not None else None
    computed_by = _computed_by() if store is not None else {}
    # Every (setting, batch), with its stored part where one was saved for this identity: the
    # bar starts at the loaded count, so its rate and time left count computed batches only.
    plan = []
    for setting in settings:
        n = env.horizon if setting.n_context_transitions is None else setting.n_context_transitions
        for batch in batches:
            saved_as = None
            if store is not None:
                meta = batch_identity(identity, setting.name, target_ids[batch], size, models)
                saved_as = (store / f"{setting.name}_tasks_{batch[0]}-{batch[-1]}.ckpt", meta, computed_by)
            stored = None if saved_as is None else _stored_batch(*saved_as[:2], batch.size, output_shapes)
            plan.append((setting, n, batch, saved_as, stored))
    n_loaded = sum(stored is not None for *_, stored in plan)
    other_shares = {i for i, (*_, stored) in enumerate(plan) if stored is None and i % n_shares != part_of}
    parts: dict[str, list] = {setting.name: [] for setting in settings}
    total = len(plan) - len(other_shares)
    with tqdm(total=total, initial=n_loaded, desc="evaluate", unit="batch", dynamic_ncols=True) as bar:
        for i, (setting, n, batch, saved_as, stored) in enumerate(plan):
            if i in other_shares:
                continue
            if stored is None:
                bar.set_postfix_str(f"{setting.name}, tasks {batch[0]}-{batch[-1]}")
                padded = np.resize(target_ids[batch], size)  # repeats, dropped below
                args = (meta_params, cnp_model, keys, n, jnp.asarray(padded), int(batch[0]))
                stored = _computed_batch(evaluate, args, batch.size, saved_as)
                bar.update()
            parts[setting.name].append(stored)
    if other_shares:
        raise EvaluationShareStored(
            f"share {part_of} of {n_shares} of the evaluation is stored in {store}; {len(other_shares)} of "
            f"the {len(plan)} batches belong to other shares: copy their *.ckpt into {store} and "
            "run again without --eval-share to finish"
        )
    results = {
        name: jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *setting_parts)
        for name, setting_parts in parts.items()
    }
    if n_loaded:
        log.info("evaluation: %d of %d batches loaded from %s", n_loaded, len(plan), store)
    return results


def batch_evaluator(
    env: Environment,
    norml_cfg: NormlConfig,
    cnp_cfg: CNPConfig,
    eval_cfg: EvalConfig,
    n_seeds: int,
    mesh=None,
    keep_rollouts: bool = True,
):
    """The jitted evaluation of one batch of target tasks for ``n_seeds`` training seeds:
    ``(meta params [seeds], CNP models [seeds], keys [seeds], n_context, task_ids [tasks],
    first_task) -> TaskEvaluation`` with leaves ``[seeds, tasks, eval_seeds, ...]`` (rollouts
    ``None`` without ``keep_rollouts``). One compile serves every setting (``n_context`` is traced)
    and every batch of one size; ``first_task`` offsets the per-task keys."""
    evaluator = Evaluator(env, norml_cfg, CNP(env.obs_dim, env.act_dim, cnp_cfg), eval_cfg, mesh)

    @jax.jit
    def evaluate(meta_params, cnp_model, keys, n_context, task_ids, first_task):
        targets = env.task_params(task_ids)
        one_seed = lambda m, c, k: evaluator.evaluate_tasks(m, c, targets, k, n_context, first_task)
        result = seed_map(one_seed, n_seeds)(meta_params, cnp_model, keys)
        return result if keep_rollouts else result.without_rollouts()

    return evaluate


def batch_output_shapes(evaluate, meta_params, cnp_model, keys: jax.Array, size: int):
    """The output shapes of :func:`batch_evaluator`'s ``evaluate`` for batches of ``size`` target
    tasks (every setting's: the context size is traced), from ``jax.eval_shape``: nothing runs."""
    return jax.eval_shape(evaluate, meta_params, cnp_model, keys, 0, jnp.zeros(size, jnp.int32), 0)


def _evaluation_identity(cfg: ExperimentConfig) -> dict:
    """What, beside the trained models and the batch, decides an evaluation batch's result: the
    run's config record but for its logging-only fields."""
    return _identity_of_record(config_record(cfg))


def _identity_of_record(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in LOGGING_ONLY_FIELDS}


def stored_evaluation(out: Path) -> dict[str, dict]:
    """What the unfinished evaluation of the run in ``out`` has stored so far: the batches in
    ``out/evaluation`` computed for the run's ``config.json``, joined in task order
    -> ``{setting: {"task_ids": [tasks], "returns": {method: [seeds, tasks, eval_seeds]}}}``.

    Raises :class:`FileFormatError` where no batch of this config is stored, or where the batches
    were computed with more than one set of trained models."""
    identity = _identity_of_record(read_json(out / "config.json", "run config"))
    batches: dict[str, list[tuple[list[int], dict]]] = {}
    models = set()
    for path in sorted((out / "evaluation").glob("*.ckpt")):
        tree, meta = read_checkpoint_tree(path)
        if meta.get("identity") != identity:
            continue  # computed under an earlier eval config of this run; resuming recomputes it
        models.add(meta.get("models"))
        batches.setdefault(meta["setting"], []).append((meta["task_ids"], tree["returns"]))
    if not batches:
        raise FileFormatError(f"{out} holds no evaluation batch computed for its config.json")
    if len(models) > 1:
        raise FileFormatError(
            f"{out}: its evaluation batches were computed with {len(models)} sets of trained models"
        )
    stored = {}
    for setting, parts in batches.items():
        parts.sort(key=lambda part: part[0][0])
        stored[setting] = {
            "task_ids": [int(i) for ids, _ in parts for i in ids],
            "returns": {m: np.concatenate([np.asarray(r[m]) for _, r in parts], axis=1) for m in parts[0][1]},
        }
    return stored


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


def _computed_by() -> dict:
    """Who computes an evaluation batch: the git state (:func:`provenance.git_commit`) and the
    device kind, recorded beside the batch, not part of what it must match to be reused."""
    return {"git": provenance.git_commit(), "device": provenance.devices()["device_kind"]}


def _computed_batch(evaluate, args: tuple, n_kept: int, saved_as: tuple[Path, dict, dict] | None):
    """``evaluate(*args)`` on the host, cut to its first ``n_kept`` tasks (the rest pad the
    batch); with ``saved_as = (path, meta, computed_by)``, saved to ``path`` with ``meta`` and
    ``"computed"``: ``computed_by`` (:func:`_computed_by`) and the batch's seconds (its compile
    included unless :func:`fitting_batch_size` compiled it before)."""
    start = time.perf_counter()
    part = jax.tree_util.tree_map(lambda x: x[:, :n_kept], to_host(evaluate(*args)))
    if saved_as is not None:
        path, meta, computed_by = saved_as
        computed = {**computed_by, "seconds": round(time.perf_counter() - start, 3)}
        save_checkpoint(path, part, {**meta, "computed": computed})
    return part


def _stored_batch(path: Path, meta: dict, n_kept: int, shapes):
    """The evaluation batch saved in ``path`` if its metadata are ``meta`` (beside what computed
    it), else None (missing, unreadable or computed otherwise: the caller computes it again).
    ``shapes()``: the padded batch's output shapes (``jax.eval_shape``), called only where a
    matching file exists."""
    try:
        if not path.exists() or _without_computed(read_checkpoint_meta(path)) != meta:
            return None
        template = jax.tree_util.tree_map(
            lambda s: np.zeros((s.shape[0], n_kept, *s.shape[2:]), s.dtype), shapes()
        )
        return load_checkpoint(path, template)[0]
    except FileFormatError as err:
        log.warning("evaluation batch %s is computed again: %s", path.name, err)
        return None


def _without_computed(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k != "computed"}


def stored_batches_computed(store: Path, identity: dict, models: str) -> list[dict]:
    """The ``"computed"`` records (git state, device, seconds) of the evaluation batches in
    ``store`` that were computed for ``identity`` with the models of digest ``models``
    (:func:`batch_identity`, :func:`models_digest`), in file-name order; batches saved before
    these were recorded are left out. A resumed evaluation's batches may come from several
    processes, commits or machines."""
    computed = []
    for path in sorted(store.glob("*.ckpt")):
        try:
            meta = read_checkpoint_meta(path)
        except FileFormatError:
            continue
        if meta.get("identity") == identity and meta.get("models") == models and "computed" in meta:
            computed.append(meta["computed"])
    return computed


def task_batches(n_tasks: int, per_batch: int, multiple: int = 1) -> tuple[int, list[np.ndarray]]:
    """Consecutive target-task indices in batches of ``per_batch`` (0: one batch of all)
    -> ``(size, batches)``: ``size``, the compiled batch size, is rounded up to a multiple of
    ``multiple`` (the device count, so the task axis shards evenly); a batch shorter than
    ``size`` (the last, or a single one) is padded to it by the caller."""
    size = n_tasks if per_batch <= 0 else min(per_batch, n_tasks)
    starts = range(0, n_tasks, size)
    batches = [np.arange(start, min(start + size, n_tasks)) for start in starts]
    return -(-size // multiple) * multiple, batches


EVALUATION_ONLY_FIELDS = ("eval", "reuse_training_from")
# change what is logged or checked, not what is trained
LOGGING_ONLY_FIELDS = ("diagnostics_every", "max_diverged_fraction")
# choose the engine that steps the same physics, not the model: an evaluation-only run may test
# the trained models on another engine (the record names the evaluation's, each chunk the training's)
ENGINE_FIELDS = ("env.backend", "env.warp_max_worlds")


def _training_fields(record: dict) -> dict:
    """A config record without its evaluation-only fields, one level flattened (``"cnp.n_steps"``)."""
    flat = {}
    for name, value in record.items():
        if name in EVALUATION_ONLY_FIELDS + LOGGING_ONLY_FIELDS:
            continue
        if isinstance(value, dict):
            flat.update({f"{name}.{field}": v for field, v in value.items()})
        else:
            flat[name] = value
    return flat


def recorded_with_defaults(cfg, saved: dict, wanted: dict) -> dict:
    """A flattened training record ``saved`` with every field of ``wanted`` it lacks at that
    field's default: a run recorded before a setting existed ran with its default."""
    return {**{k: _field_default(cfg, k) for k in wanted if k not in saved}, **saved}


def _field_default(cfg, dotted: str):
    """The dataclass default of ``cfg``'s field ``"group.name"`` or ``"name"``, as recorded."""
    *groups, name = dotted.split(".")
    owner = cfg
    for group in groups:
        owner = getattr(owner, group)
    field = {f.name: f for f in dataclasses.fields(owner)}[name]
    if field.default is not dataclasses.MISSING:
        return _jsonable(field.default)
    if field.default_factory is not dataclasses.MISSING:
        return _jsonable(field.default_factory())
    return None


def training_differences(saved: dict, wanted: dict, may_differ: tuple[str, ...] = ENGINE_FIELDS) -> list[str]:
    """The fields of two flattened training records (:func:`_training_fields`) that differ,
    sorted: every field either record has but those in ``may_differ`` (by default the physics
    engine, ``ENGINE_FIELDS``, which steps the same physics)."""
    keys = saved.keys() | wanted.keys()
    return sorted(k for k in keys if saved.get(k) != wanted.get(k) and k not in may_differ)


def load_trained(src: Path, cfg: ExperimentConfig, seeds: tuple[int, ...]):
    """The meta-policy and CNP of the finished run in ``src``, whose config must be ``cfg``'s but
    for the evaluation- and logging-only fields and the physics engine
    -> ``(meta params [seeds], CNP models [seeds], meta-training history, CNP history)``."""
    if Path(cfg.out).resolve() == src.resolve():
        raise RunFolderError("--reuse-training-from must name another folder than --out")
    saved_record = read_config_record(src / "config.json", cfg)
    try:  # a key that is neither a field nor a fact (a field renamed since) is refused here
        check_record_fields(saved_record)
    except FileFormatError as err:
        raise FileFormatError(f"{src / 'config.json'}: {err}") from None
    saved = _training_fields(saved_record)
    wanted = _training_fields(config_record(cfg))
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


def _evaluation_estimate(cfg: ExperimentConfig, meta_jsonl: Path) -> float | None:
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


def run_experiment(cfg: ExperimentConfig, command: str | None = None) -> dict:
    """Run (or resume) the whole protocol for ``cfg`` -> the results record also saved to disk.

    The record's ``provenance`` names ``command`` (default: this process's command line), the
    source commit, the package versions and the devices.

    Seeds ``cfg.seed_list`` train together (vmapped); with several devices the task axes are
    sharded over all of them. With ``cfg.reuse_training_from`` set the training stages do not
    run: the meta-policy and CNP of that finished run are evaluated under ``cfg.eval``.
    """
    spec = cfg.spec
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
        record = _run_stages(
            cfg, spec, out, seeds, devices, resuming, trained, seconds, provenance.provenance(command)
        )
        return record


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
) -> dict:
    """The stages of ``run_experiment`` in the claimed run folder ``out``; ``trained``: the
    reused ``(meta params, CNP models, meta-training history, CNP history)`` of an
    evaluation-only run, else None; ``origin``: the record's provenance."""
    _setup_logging(out)
    log.info("%s run in %s (%s)", cfg.env.name, out, "resuming" if resuming else "new")
    mesh = batch_mesh()
    log.info(
        "seeds %s on %d device(s): %s; physics: %s", seeds, len(devices), devices, physics_backend(cfg.env)
    )
    if trained is not None:
        meta_params, cnp_model, meta_history, cnp_history = trained
        log.info("evaluating the meta-policy and CNP trained in %s", cfg.reuse_training_from)
    else:
        progress = RunProgress(("meta-train", "cnp", "evaluate"))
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
        progress.set_estimate("evaluate", _evaluation_estimate(cfg, out / "logs" / "meta_train.jsonl"))
        start = time.perf_counter()
        cnp_model, cnp_history = cnp_stage(
            cfg.env, cfg.norml, cfg.cnp, out, seeds, mesh, progress, run_identity(cfg)
        )
        seconds["cnp_train"] = time.perf_counter() - start
    start = time.perf_counter()
    store, identity = out / "evaluation", _evaluation_identity(cfg)
    evaluations = evaluate_stage(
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
        identity=identity,
        share=cfg.eval_share,
    )
    seconds["evaluate"] = time.perf_counter() - start
    batches_computed = stored_batches_computed(store, identity, models_digest(meta_params, cnp_model))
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
    shutil.rmtree(store, ignore_errors=True)  # the finished evaluation's batches are in the record
    log.info("done: %s", json.dumps(seconds))
    check_physics(record["physics"], cfg.max_diverged_fraction, out)
    return record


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
