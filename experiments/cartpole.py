"""Cart-pole with a hidden angle-sensor bias (paper Fig. 3):
``python -m experiments.cartpole [--preset paper|tuned|full_obs|quick]``.

Two test settings: the adaptation reads only the first 5 or the first 50 transitions of one real
rollout (NORML-1 and MWCNP's context); ORACLE reads 25 full real rollouts.

Presets: ``paper`` (the default) is the setup of the NoRML reference code behind the paper's
numbers: its normalised observation (the velocities hidden at -1), its sampler (25 windows of
500 steps with resets, completed episodes only), reward 0 on the failing step, its cart-pole
NORML config. ``tuned`` is ``paper`` with the outer update the search of results/README.md chose
(``python -m experiments.outer_search cartpole`` and the 1000-iteration runs beside it): the
reference's single policy-gradient step at a constant outer rate (``norml.lr_schedule``) instead
of one decayed to 0; several clipped epochs (``norml.outer_epochs``) did worse here. ``full_obs`` is the earlier setup (the full sensed state, one episode per rollout,
reward 1 on every step), which the committed ``results/cartpole_cpu*`` runs used. ``quick`` is a
small run of ``paper``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from experiments.cli import experiment_main
from mwcnp_jax.adapt import EvalConfig
from mwcnp_jax.cnp import CNPConfig
from mwcnp_jax.config import ExperimentConfig, ExperimentSpec, Setting
from mwcnp_jax.envs.cartpole import CartpoleEnv
from mwcnp_jax.norml import REFERENCE_CONFIGS

SPEC = ExperimentSpec(
    metric="post_update_return",
    settings=(Setting("5-tuples", 5), Setting("50-tuples", 50)),
    paper={
        "5-tuples": {
            "MWCNP": {"mean": 386.44, "std": 159.27, "median": None},
            "NORML-1": {"mean": 110.11, "std": 138.97, "median": None},
        },
        "50-tuples": {
            "MWCNP": {"mean": 447.67, "std": 113.97, "median": None},
            "NORML-1": {"mean": 302.33, "std": 159.27, "median": None},
        },
    },
    figures=("per_task", "paired_differences"),
)

# One pre-update and one post-update rollout slot of every task batch go to the dataset: at 1000
# iterations x 10 tasks x 2 x 500 steps that is at most 1e7 transitions, about 400 MB.
CARTPOLE_NORML = dataclasses.replace(REFERENCE_CONFIGS["cartpole_norml"], log_rollouts_per_phase=1)
REFERENCE_NORML = dataclasses.replace(CARTPOLE_NORML, sampler="window")
REFERENCE_ENV = CartpoleEnv(observation="reference", failure_reward=0.0)


# Cart-pole experiment: NoRML meta-training, CNP with a termination head, 5/50-tuple tests.
PAPER = ExperimentConfig(
    out=Path("runs/cartpole"),
    env=REFERENCE_ENV,
    norml=REFERENCE_NORML,
    cnp=CNPConfig(max_context=50, n_targets=64, batch_tasks=64, n_steps=4000, steps_per_chunk=500),
    eval=EvalConfig(),
    spec=SPEC,
)

PRESETS = {
    "paper": PAPER,
    "tuned": dataclasses.replace(
        PAPER,
        out=Path("runs/cartpole_tuned"),
        norml=dataclasses.replace(REFERENCE_NORML, lr_schedule="constant"),
    ),
    "full_obs": dataclasses.replace(
        PAPER, out=Path("runs/cartpole_full_obs"), env=CartpoleEnv(), norml=CARTPOLE_NORML
    ),
    "quick": dataclasses.replace(
        PAPER,
        out=Path("runs/cartpole_quick"),
        norml=dataclasses.replace(REFERENCE_NORML, n_iterations=40, rollouts_per_task=5),
        cnp=CNPConfig(max_context=50, n_targets=32, batch_tasks=32, n_steps=400, steps_per_chunk=200),
        eval=EvalConfig(n_seeds=2, n_eval_rollouts=5),
        meta_chunk_iterations=20,
    ),
}

main = experiment_main(PRESETS, prog="python -m experiments.cartpole")

if __name__ == "__main__":
    main()
