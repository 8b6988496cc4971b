"""How a run, or its evaluation, ended."""

from __future__ import annotations

import dataclasses
import enum


class RunStatus(enum.Enum):
    """``FINISHED``: the results are written. ``SHARE_STORED``: this process's share of the
    evaluation (``eval_share``) is stored and other shares' batches are missing, so the run
    stops unfinished, as asked: run again with every share's batches in one folder to finish."""

    FINISHED = "finished"
    SHARE_STORED = "share stored"


@dataclasses.dataclass(frozen=True)
class RunResult:
    """What :func:`mwcnp_jax.experiment.run.run_experiment` returns: ``status``, the results
    record (as in ``results.json``; None unless ``FINISHED``) and a one-line ``message`` saying
    why a run stopped unfinished (empty when ``FINISHED``)."""

    status: RunStatus
    record: dict | None = None
    message: str = ""
