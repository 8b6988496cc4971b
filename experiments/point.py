"""The 2-D point agent (paper Table 1): ``python -m experiments.point [--preset quick]``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from experiments.cli import experiment_main
from mwcnp_jax.adapt import EvalConfig
from mwcnp_jax.cnp import CNPConfig
from mwcnp_jax.config import ExperimentConfig, ExperimentSpec, Setting
from mwcnp_jax.envs.point import PointEnv
from mwcnp_jax.norml import REFERENCE_CONFIGS

SPEC = ExperimentSpec(
    metric="post_update_loss",
    settings=(Setting("1-rollout"),),
    paper={
        "1-rollout": {
            "MWCNP": {"mean": 1.74, "std": 0.65, "median": 1.75},
            "NORML-1": {"mean": 12.23, "std": 7.81, "median": 12.17},
            "ORACLE": {"mean": 1.15, "std": 0.59, "median": 0.84},
        }
    },
    figures=("per_task", "paired_differences", "point_trajectories"),
)


# Point-agent experiment: NoRML meta-training, CNP, and the 1-rollout test protocol.
PAPER = ExperimentConfig(
    out=Path("runs/point"),
    env=PointEnv(),
    norml=REFERENCE_CONFIGS["point_norml"],
    cnp=CNPConfig(max_context=10, n_targets=32, batch_tasks=64, n_steps=3000, steps_per_chunk=500),
    eval=EvalConfig(),
    spec=SPEC,
)

PRESETS = {
    "paper": PAPER,
    # The stronger outer update chosen by `python -m experiments.outer_search point`: 3 clipped
    # epochs a meta-iteration at a third of the reference's outer rate, still decayed to 0.
    "tuned": dataclasses.replace(
        PAPER,
        out=Path("runs/point_tuned"),
        norml=dataclasses.replace(REFERENCE_CONFIGS["point_norml"], outer_epochs=3, outer_lr=2e-3),
    ),
    "quick": dataclasses.replace(
        PAPER,
        out=Path("runs/point_quick"),
        norml=dataclasses.replace(
            REFERENCE_CONFIGS["point_norml"], n_iterations=200, rollouts_per_task=10, log_rollouts_per_phase=5
        ),
        cnp=CNPConfig(max_context=10, n_targets=16, batch_tasks=32, n_steps=600, steps_per_chunk=300),
        eval=EvalConfig(n_seeds=2, n_eval_rollouts=10),
        meta_chunk_iterations=100,
    ),
}

main = experiment_main(PRESETS, prog="python -m experiments.point")

if __name__ == "__main__":
    main()
