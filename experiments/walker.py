"""Walker2d with random masses, inertias, frictions and damping, in MJX (paper Fig. 4, Table 3):
``python -m experiments.walker [--preset quick]``.

No reference NoRML config exists for the Walker. The default below was chosen from the nearest
reference (HalfCheetah: gamma 0.99, whitened returns) and the cart-pole config (learned
per-parameter inner rates and offset), with all 40 meta-training tasks in every iteration so the
GPU runs 1000 environments per rollout phase. The offset ``e`` learns at a tenth of the outer
rate (``offset_lr_scale=0.1``), chosen by ``python -m experiments.walker_search``: at the full
rate ``e`` became the meta-update again and did the whole adaptation (results/README.md).

Presets: ``paper``: 1000-step episodes, the scale the paper's returns suggest; ``h200``: 200-step
episodes (PEARL / ProMP); ``tuned``: ``h200`` with the cart-pole's stronger outer update (the
reference step at a constant outer rate, not one decayed to 0) over 600 iterations, logging every
third iteration's rollouts so that the dataset keeps the size of ``h200``'s; ``h200_full_offset_lr``: the setup of the committed
``results/walker_h100`` run (200-step episodes, ``e`` at the full outer rate).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from experiments.cli import experiment_main
from mwcnp_jax.adapt import EvalConfig
from mwcnp_jax.cnp import CNPConfig
from mwcnp_jax.config import ExperimentConfig, ExperimentSpec, Setting
from mwcnp_jax.envs.walker import WalkerEnv
from mwcnp_jax.norml import NormlConfig

SPEC = ExperimentSpec(
    metric="post_update_return",
    settings=(Setting("1-rollout"),),
    paper={
        "1-rollout": {
            "MWCNP": {"mean": 1389.43, "std": 862.32, "median": 1115.65},
            "NORML-1": {"mean": 1217.93, "std": 810.48, "median": 944.86},
            "ORACLE": {"mean": 1268.46, "std": 878.26, "median": 956.25},
        }
    },
    figures=("violins", "per_task", "paired_differences"),
)

WALKER_NORML = NormlConfig(
    gamma=0.99,
    inner_lr=1e-3,
    learn_inner_lr=True,
    use_offset=True,
    outer_lr=1e-3,
    log_std_init=-1.0,
    n_iterations=200,
    tasks_per_iteration=40,
    rollouts_per_task=25,
    whiten_advantages=True,
    max_grad_norm=10.0,
    log_rollouts_per_phase=1,
    offset_lr_scale=0.1,
)


# Walker experiment: NoRML on 40 meta-training tasks, tested on 100 unseen tasks; 200-step episodes.
H200 = ExperimentConfig(
    out=Path("runs/walker_h200"),
    env=WalkerEnv(horizon=200),
    norml=WALKER_NORML,
    cnp=CNPConfig(max_context=200, n_targets=64, batch_tasks=64, n_steps=4000, steps_per_chunk=1000),
    eval=EvalConfig(),
    meta_chunk_iterations=20,
    spec=SPEC,
)

# The paper's scale: 1000-step episodes. The dataset keeps one rollout per phase of every 100th
# iteration in float16 (2 x 40 task batches of 2 x 1000 steps per seed: 12.5 MiB, 37.6 MiB for
# 3 seeds), so what a resumed run carries between chunks stays small. The evaluation takes as many
# target tasks per call (at most 25) as fit the device's free memory.
PAPER = dataclasses.replace(
    H200,
    out=Path("runs/walker"),
    env=WalkerEnv(horizon=1000),
    norml=dataclasses.replace(WALKER_NORML, log_every_iterations=100, log_dtype="float16"),
)

PRESETS = {
    "paper": PAPER,
    "h200": H200,
    "tuned": dataclasses.replace(
        H200,
        out=Path("runs/walker_tuned"),
        norml=dataclasses.replace(
            WALKER_NORML, lr_schedule="constant", n_iterations=600, log_every_iterations=3
        ),
        meta_chunk_iterations=30,
    ),
    "h200_full_offset_lr": dataclasses.replace(
        H200,
        out=Path("runs/walker_h200_full_offset_lr"),
        norml=dataclasses.replace(WALKER_NORML, offset_lr_scale=1.0),
    ),
    "quick": dataclasses.replace(
        H200,
        out=Path("runs/walker_quick"),
        env=WalkerEnv(horizon=30, num_target_tasks=4),
        norml=dataclasses.replace(WALKER_NORML, n_iterations=4, tasks_per_iteration=4, rollouts_per_task=4),
        cnp=CNPConfig(max_context=30, n_targets=16, batch_tasks=8, n_steps=100, steps_per_chunk=50),
        eval=EvalConfig(n_seeds=1, n_eval_rollouts=2, n_adaptation_rollouts=4),
        meta_chunk_iterations=2,
    ),
}

main = experiment_main(PRESETS, prog="python -m experiments.walker")

if __name__ == "__main__":
    main()
