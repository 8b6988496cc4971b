"""The chunk loop every training stage runs: a Python loop over jitted chunks, one progress bar,
and callbacks after each chunk for what the caller keeps (a checkpoint, a log, progress lines).

    state, history = run_chunks(step, state, range(0, n), label="cnp", unit="step",
                                units_per_chunk=100, on_chunk=checkpoint.save)

``step(state, chunk) -> (state, host_state, rows)`` runs one chunk; ``rows`` (the chunk's summary
first) join the history. :class:`ChunkCheckpoint` is the run folder's callback: it saves the
host state with the history after each chunk and resumes from it. :class:`ChunkedStage` is a
training stage on top: its step, chunk count and initial state, run fresh or from a checkpoint.
"""

from __future__ import annotations

import abc
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from mwcnp_jax import provenance
from mwcnp_jax.checkpoint import load_checkpoint, save_checkpoint
from mwcnp_jax.errors import MwcnpError
from mwcnp_jax.experiment.stages import Stage
from mwcnp_jax.experiment.state import checkpoint_meta
from mwcnp_jax.io import atomic_write_text
from mwcnp_jax.progress import RunProgress

log = logging.getLogger("mwcnp_jax")

ChunkStep = Callable[[Any, int], tuple[Any, Any, list[dict]]]
"""``(state, chunk) -> (state, host_state, rows)``: one chunk of a stage."""
OnChunk = Callable[[int, Any, list[dict]], None]
"""``(chunk, host_state, history)``: called after each chunk, its rows in ``history``."""
ProgressFn = Callable[[int, int, list[dict]], None]
"""``(chunks done, n_chunks, history)``: called after each chunk, after ``OnChunk``."""


class NumericalFaultError(MwcnpError, RuntimeError):
    """Training produced non-finite updates; the last good checkpoint is kept."""


def run_chunks(
    step: ChunkStep,
    state,
    chunks: range,
    *,
    label: str,
    unit: str = "chunk",
    units_per_chunk: int = 1,
    history: list[dict] | None = None,
    postfix: Callable[[dict], dict] | None = None,
    on_chunk: OnChunk | None = None,
    progress_fn: ProgressFn | None = None,
    provenance_fn: Callable[[], dict] | None = provenance.computed_by,
) -> tuple[Any, list[dict]]:
    """Run a stage's ``chunks`` (``chunks.stop``: the stage's chunk count) under one progress bar
    ``label`` -> ``(the last state, history)``.

    After each chunk its ``rows`` join ``history`` (default: a new list), the summary row
    ``rows[0]`` given the chunk's wall time as ``seconds`` and ``provenance_fn()``'s items
    (default :func:`mwcnp_jax.provenance.computed_by`; None: nothing); then ``on_chunk(chunk, host_state, history)``
    and ``progress_fn(chunk + 1, n_chunks, history)`` are called. ``postfix(rows[0])`` is the
    bar's postfix dict. An exception in ``step`` or a callback closes the bar and propagates.
    """
    history = [] if history is None else history
    n_chunks = chunks.stop
    with tqdm(
        total=n_chunks * units_per_chunk,
        initial=chunks.start * units_per_chunk,
        desc=label,
        unit=unit,
        dynamic_ncols=True,
    ) as bar:  # closed on an error too
        for chunk in chunks:
            start = time.perf_counter()
            state, host_state, rows = step(state, chunk)
            rows[0]["seconds"] = time.perf_counter() - start
            if provenance_fn is not None:
                rows[0].update(provenance_fn())
            history.extend(rows)
            if on_chunk is not None:
                on_chunk(chunk, host_state, history)
            log.info("%s chunk %d: %s", label, chunk, rows[0])
            bar.update(units_per_chunk)
            if postfix is not None:
                bar.set_postfix(postfix(rows[0]))
            if progress_fn is not None:
                progress_fn(chunk + 1, n_chunks, history)
    return state, history


def progress_lines(progress: RunProgress, label: str, unit: str, units_per_chunk: int) -> ProgressFn:
    """A ``progress_fn`` that prints ``progress``'s line for stage ``label`` after each chunk,
    its time left from the history's timed chunks (:meth:`RunProgress.chunk_done`)."""

    def progress_fn(chunks_done: int, n_chunks: int, history: list[dict]) -> None:
        seconds = [r["seconds"] for r in history if "seconds" in r]
        progress.chunk_done(label, chunks_done, n_chunks, units_per_chunk, unit, seconds)

    return progress_fn


class ChunkCheckpoint:
    """A stage's checkpoint file ``path`` of ``n_chunks`` chunks and its metrics log
    ``jsonl_path`` (the history, a row a line). ``identity``, where given, joins the checkpoint's
    metadata as ``"run"``."""

    def __init__(self, path: Path, jsonl_path: Path, n_chunks: int, identity: dict | None = None):
        self.path, self.jsonl_path, self.n_chunks, self.identity = path, jsonl_path, n_chunks, identity

    def resume(self, state, label: str) -> tuple[Any, int, list[dict]]:
        """The checkpoint restored into ``state``'s structure, if it exists
        -> ``(state, chunks done, history)``; else ``(state, 0, [])``."""
        if not self.path.exists():
            return state, 0, []
        meta = checkpoint_meta(self.path, self.n_chunks)
        state, _ = load_checkpoint(self.path, state)
        log.info("%s: resuming after chunk %d of %d", label, meta["chunks_done"], self.n_chunks)
        return state, meta["chunks_done"], meta["history"]

    def save(self, chunk: int, host_state, history: list[dict]) -> None:
        """An :data:`OnChunk`: rewrite the checkpoint (``host_state`` after ``chunk``, with the
        chunks done and ``history``) and the metrics log."""
        meta: dict = {"chunks_done": chunk + 1, "history": history}
        save_checkpoint(
            self.path, host_state, meta if self.identity is None else {**meta, "run": self.identity}
        )
        atomic_write_text(self.jsonl_path, "".join(json.dumps(r) + "\n" for r in history))


def check_skipped(label: str, metrics: dict, chunk: int) -> None:
    """``metrics``: one chunk's host metrics, with an ``update_skipped`` flag per update. Logs the
    skipped updates; raises :class:`NumericalFaultError` when more than half were skipped."""
    skipped = int(np.sum(metrics["update_skipped"]))
    total = int(np.size(metrics["update_skipped"]))
    if skipped:
        log.warning(
            "%s chunk %d: %d of %d updates skipped for non-finite gradients", label, chunk, skipped, total
        )
    if skipped * 2 > total:
        raise NumericalFaultError(
            f"{label}: {skipped} of {total} updates in chunk {chunk} had non-finite gradients; "
            "stopped, keeping the last good checkpoint"
        )


def chunk_summary(metrics: dict, chunk: int) -> dict:
    """Host metrics of one chunk -> their means (sums for flags and integer counts)."""
    row: dict[str, float] = {"chunk": chunk}
    for name, values in metrics.items():
        values = np.asarray(values)
        counted = values.dtype == bool or np.issubdtype(values.dtype, np.integer)
        row[name] = int(values.sum()) if counted else float(values.mean())
    return row


class ChunkedStage(abc.ABC):
    """A training stage run chunk by chunk. A subclass sets :attr:`stage` (its row of the stage
    table), :attr:`n_chunks`, :attr:`units_per_chunk` and :attr:`initial` (the state before
    training), and defines :meth:`step` (a :data:`ChunkStep`); :meth:`before` and
    :meth:`postfix` are optional."""

    stage: Stage
    n_chunks: int
    units_per_chunk: int
    initial: Any

    @abc.abstractmethod
    def step(self, state, chunk: int) -> tuple[Any, Any, list[dict]]:
        """One chunk: ``(state, chunk) -> (state, host_state, rows)``."""

    def before(self, state, done_chunks: int, history: list[dict]) -> None:
        """Called before the chunks after ``done_chunks`` run (a memory check, a first row);
        by default nothing."""
        return None

    def postfix(self, row: dict) -> dict:
        """The progress bar's postfix after a chunk of summary ``row``."""
        return {}

    def run(
        self,
        state=None,
        done_chunks: int = 0,
        history: list[dict] | None = None,
        on_chunk: OnChunk | None = None,
        progress_fn: ProgressFn | None = None,
    ) -> tuple[Any, list[dict]]:
        """The chunks after ``done_chunks`` from ``state`` (default :attr:`initial`)
        -> ``(state, history)`` (:func:`run_chunks`)."""
        state = self.initial if state is None else state
        history = [] if history is None else history
        self.before(state, done_chunks, history)
        return run_chunks(
            self.step,
            state,
            range(done_chunks, self.n_chunks),
            label=self.stage.label,
            unit=self.stage.unit,
            units_per_chunk=self.units_per_chunk,
            history=history,
            postfix=self.postfix,
            on_chunk=on_chunk,
            progress_fn=progress_fn,
        )

    def checkpoint(self, out: Path, identity: dict | None = None) -> ChunkCheckpoint:
        """This stage's checkpoint and metrics log in run folder ``out``."""
        return ChunkCheckpoint(
            self.stage.checkpoint_path(out), self.stage.log_path(out), self.n_chunks, identity
        )

    def run_saved(
        self,
        checkpoint: ChunkCheckpoint,
        resumed: tuple[Any, int, list[dict]],
        progress: RunProgress | None = None,
    ) -> tuple[Any, list[dict]]:
        """:meth:`run` from ``resumed`` (:meth:`ChunkCheckpoint.resume`'s ``(state, chunks done,
        history)``), saving ``checkpoint`` after each chunk and printing ``progress``'s lines
        (default: a ``RunProgress`` of this stage alone) -> ``(state, history)``."""
        label = self.stage.label
        progress = progress or RunProgress((label,))
        state, done_chunks, history = resumed
        state, history = self.run(
            state,
            done_chunks,
            history,
            on_chunk=checkpoint.save,
            progress_fn=progress_lines(progress, label, self.stage.unit, self.units_per_chunk),
        )
        progress.stage_done(label)
        return state, history
