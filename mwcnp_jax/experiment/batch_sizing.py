"""How many target tasks one evaluation call takes: the asked size, fewer where the compiled
program would not fit the device's free memory, fewer again after an out-of-memory error."""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np

from mwcnp_jax.memory import GIB, available_bytes, needed_bytes

log = logging.getLogger("mwcnp_jax")


def task_batches(n_tasks: int, per_batch: int, multiple: int = 1) -> tuple[int, list[np.ndarray]]:
    """Consecutive target-task indices in batches of ``per_batch`` (0: one batch of all)
    -> ``(size, batches)``: ``size``, the compiled batch size, is rounded up to a multiple of
    ``multiple`` (the device count, so the task axis shards evenly); a batch shorter than
    ``size`` (the last, or a single one) is padded to it by the caller."""
    size = n_tasks if per_batch <= 0 else min(per_batch, n_tasks)
    starts = range(0, n_tasks, size)
    batches = [np.arange(start, min(start + size, n_tasks)) for start in starts]
    return -(-size // multiple) * multiple, batches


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
    """The largest of :func:`batch_size_candidates` whose compiled
    :func:`mwcnp_jax.experiment.evaluate.batch_evaluator` call (``models``: its first three
    arguments) fits the free memory (:mod:`mwcnp_jax.memory`, with a tenth kept free), each size
    after the first chosen from the last estimate scaled to the batch; ``per_batch``'s size (0:
    all tasks) where free memory is not known. The compiles are the ones the calls would do
    (jit's cache serves them)."""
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
