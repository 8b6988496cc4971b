"""The typed configuration of one experiment run, read by
:func:`mwcnp_jax.experiment.run.run_experiment`.

An :class:`ExperimentConfig` holds everything a run needs: where it writes, its seeds, the
environment, the NoRML, CNP and evaluation configs, and the :class:`ExperimentSpec` (the metric,
the test settings, the paper's numbers and the figures) that the experiment fixes::

    cfg = ExperimentConfig(env=PointEnv(), spec=spec, out=Path("runs/point"))
    result = run_experiment(cfg)             # result.record: the results record
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Annotated, ClassVar, Generic, Literal, TypeVar

import tyro

from mwcnp_jax.adapt import EvalConfig
from mwcnp_jax.cnp import CNPConfig
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.errors import ConfigError
from mwcnp_jax.experiment.stages import Stage  # noqa: F401  (the stage table, importable from here)
from mwcnp_jax.norml import NormlConfig
from mwcnp_jax.ranges import check_ranges


@dataclasses.dataclass(frozen=True)
class Setting:
    """One test setting: a name and how many real transitions the adaptation may read."""

    name: str
    n_context_transitions: int | None = None  # None: the whole real rollout


@dataclasses.dataclass(frozen=True)
class ExperimentSpec:
    """What an experiment fixes beyond its config: metric, settings, the paper's numbers, plots."""

    metric: str  # "post_update_loss" (minus the return) or "post_update_return"
    settings: tuple[Setting, ...]
    paper: dict  # {setting: {method: {"mean", "std", "median"}}}
    figures: tuple[str, ...]  # names understood by mwcnp_jax.report.FIGURES


EnvT = TypeVar("EnvT", bound=Environment)
PrngImpl = Literal["threefry2x32", "rbg", "unsafe_rbg"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExperimentConfig(Generic[EnvT]):
    """One run of the protocol: meta-train -> dataset -> CNP -> evaluate, written to ``out``."""

    out: Path = Path("runs/experiment")
    """Output folder (resumed if it holds a partial run of the same config)."""
    seed: int = 0
    """First seed of the run (training, dataset and evaluation keys derive from it)."""
    seeds: int = 1
    """Independent seeds trained together (vmapped): seed, seed + 1, ..."""
    overwrite: bool = False
    """Replace a finished run in --out."""
    meta_chunk_iterations: int = 100
    """Meta-iterations per jitted chunk (one dataset shard and checkpoint per chunk)."""
    norml_config: str | None = None
    """A reference NoRML config by name (``--norml-config cartpole_maml_laf``; the keys of
    mwcnp_jax.norml.REFERENCE_CONFIGS for this experiment's environment): its algorithm fields
    (variant, gamma, inner rate and whether it is learned, offset, outer rate, log-std init)
    replace the preset's, which keeps its sizes; --norml.* flags still override. Recorded as the
    config the norml.* fields started from."""
    diagnostics_every: int = 10
    """Log the meta-training diagnostics of every seed every N meta-iterations (and at the last)."""
    max_diverged_fraction: float = 1e-3
    """Fail the run (after writing its results, the affected rows flagged) when more than this
    share of the real steps of meta-training or of the evaluation had diverging physics."""
    prng_impl: PrngImpl = "threefry2x32"
    """JAX PRNG for the run. ``threefry2x32`` (with ``jax_threefry_partitionable``) draws what
    each key asks for whatever the batch or device count around it; ``rbg`` and ``unsafe_rbg``
    compile faster but draw a vmapped batch from its first key, so their numbers change with
    ``--eval.tasks-per-batch`` and with the device count."""
    reuse_training_from: Path | None = None
    """A finished run folder of this config (eval.* may differ): evaluate its meta-policy and CNP
    instead of training them."""
    eval_share: tuple[int, int] = (0, 1)
    """``K N``: compute only every N-th batch of target tasks of the evaluation, from the K-th
    (0-based; default ``0 1``: all of them), so that N processes or machines, each evaluating in a
    copy of the run folder with its own K, split the evaluation. A process stops once its share
    is stored (exit 0, no results); copy every share's ``evaluation/*.ckpt`` into one folder and
    run again there: it loads them all and finishes. Not part of ``config.json``."""
    env: EnvT
    norml: NormlConfig = NormlConfig()
    cnp: CNPConfig = CNPConfig()
    eval: EvalConfig = EvalConfig()
    spec: Annotated[ExperimentSpec, tyro.conf.Suppress]
    """Fixed by the experiment: not a command-line flag and not part of ``config.json``."""

    RANGES: ClassVar[dict[str, str]] = {
        "seed": "[0, 2147483647]",
        "seeds": "(0, inf)",
        "meta_chunk_iterations": "(0, inf)",
        "diagnostics_every": "(0, inf)",
        "max_diverged_fraction": "[0, 1]",
        "eval_share": "[0, inf)",  # and K < N, below
    }

    def __post_init__(self):
        check_ranges(self, self.RANGES, "")
        share, of = self.eval_share
        if not 0 <= share < of:
            raise ConfigError(f"eval_share={share} {of}: needs 0 <= K < N (K N: the K-th of N shares)")
        if self.prng_impl not in typing.get_args(PrngImpl):
            raise ConfigError(
                f"unknown PRNG implementation {self.prng_impl!r}; "
                f"choose one of {', '.join(typing.get_args(PrngImpl))}"
            )
        # settings that cannot work together, refused before any work is done
        batch_size = self.norml.logged_rollouts_per_batch * self.env.horizon
        if self.cnp.max_context > batch_size:
            raise ConfigError(
                f"cnp.max_context={self.cnp.max_context} exceeds the {batch_size} transitions "
                "logged per task batch"
            )
        if self.cnp.rollout_steps > self.env.horizon:
            raise ConfigError(
                f"cnp.rollout_steps={self.cnp.rollout_steps} exceeds the horizon {self.env.horizon}"
            )
        for setting in self.spec.settings:
            n = setting.n_context_transitions
            if n is not None and not 0 < n <= self.env.horizon:
                raise ConfigError(
                    f"setting {setting.name} reads {n} transitions; the horizon is {self.env.horizon}"
                )
        every, chunk = self.norml.log_every_iterations, self.meta_chunk_iterations
        if chunk % every and every % chunk:
            raise ConfigError(
                f"norml.log_every_iterations={every} must divide meta_chunk_iterations={chunk} "
                "or be a multiple of it"
            )
        if self.norml.n_iterations < every:
            raise ConfigError(
                f"norml.log_every_iterations={every} exceeds norml.n_iterations="
                f"{self.norml.n_iterations}: nothing would be logged"
            )
        if self.norml.n_iterations % self.meta_chunk_iterations:
            raise ConfigError(
                f"norml.n_iterations={self.norml.n_iterations} is not a multiple of "
                f"meta_chunk_iterations={self.meta_chunk_iterations}"
            )
        if self.cnp.n_steps % self.cnp.steps_per_chunk:
            raise ConfigError(
                f"cnp.n_steps={self.cnp.n_steps} is not a multiple of "
                f"cnp.steps_per_chunk={self.cnp.steps_per_chunk}"
            )

    @property
    def seed_list(self) -> tuple[int, ...]:
        """The run's seeds: ``seed .. seed + seeds - 1``."""
        return tuple(range(self.seed, self.seed + self.seeds))
