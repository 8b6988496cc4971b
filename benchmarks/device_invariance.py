"""One meta-training chunk with no mesh and with a mesh over every device, compared per iteration:
the logged observations, the pre- and post-update returns and the gradient norm.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m benchmarks.device_invariance \\
        [--prng-impl threefry2x32] [--iterations 5]
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np

from experiments.cli import entry_point
from mwcnp_jax.envs.point import PointEnv
from mwcnp_jax.norml import REFERENCE_CONFIGS, MetaTrainer
from mwcnp_jax.sharding import batch_mesh


def chunk(mesh, n_iterations: int):
    """``n_iterations`` of 8 tasks x 8 rollouts on the point env -> host (metrics, logs)."""
    cfg = dataclasses.replace(REFERENCE_CONFIGS["point_norml"], tasks_per_iteration=8, rollouts_per_task=8)
    trainer = MetaTrainer(PointEnv(), cfg, mesh)
    state = trainer.init(jax.random.PRNGKey(0))
    _, metrics, logs = jax.jit(lambda s, k: trainer.run(s, k, n_iterations))(state, jax.random.PRNGKey(1))
    return jax.device_get((metrics, logs))


def max_diff(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))


@entry_point
def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.device_invariance")
    parser.add_argument("--prng-impl", default="threefry2x32")
    parser.add_argument("--iterations", type=int, default=5)
    args = parser.parse_args()
    jax.config.update("jax_default_prng_impl", args.prng_impl)
    (m1, l1), (mn, ln) = chunk(None, args.iterations), chunk(batch_mesh(), args.iterations)
    print(f"{args.prng_impl}, 1 device against {jax.device_count()}")
    for i in range(args.iterations):
        rel = max_diff(m1["grad_norm"][i], mn["grad_norm"][i]) / abs(float(m1["grad_norm"][i]))
        print(
            f"iteration {i}: obs {max_diff(l1.obs[i], ln.obs[i]):.1e}, pre-update return "
            f"{max_diff(m1['pre_update_return'][i], mn['pre_update_return'][i]):.1e}, grad norm rel {rel:.1e}"
        )


if __name__ == "__main__":
    main()
