"""Sharding over 4 simulated CPU devices (each check in a subprocess that sets XLA_FLAGS)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from subprocess_env import subprocess_env

ROOT = Path(__file__).parents[1]


SHARDED_STEP = r"""
import dataclasses, json
import jax, jax.numpy as jnp, numpy as np
from mwcnp_jax.envs.point import PointEnv
from mwcnp_jax.norml import REFERENCE_CONFIGS, MetaTrainer
from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer, fit_normalizer, to_device_dataset
from mwcnp_jax.adapt import EvalConfig, Evaluator
from mwcnp_jax.sharding import batch_mesh

env = PointEnv()
cfg = dataclasses.replace(REFERENCE_CONFIGS["point_norml"], tasks_per_iteration=8, rollouts_per_task=4)
mesh = batch_mesh()
out = {"devices": jax.device_count(), "mesh": mesh.size}
single, sharded = MetaTrainer(env, cfg), MetaTrainer(env, cfg, mesh)
state = single.init(jax.random.PRNGKey(0))
a = jax.jit(single.step)(state, jax.random.PRNGKey(1))
b = jax.jit(sharded.step)(state, jax.random.PRNGKey(1))
out["log_shards"] = [list(s.data.shape) for s in b[2].obs.addressable_shards]
out["log_replicated"] = b[2].obs.sharding.is_fully_replicated
diff = jax.tree_util.tree_map(lambda x, y: float(jnp.max(jnp.abs(x - y))), a[0].params, b[0].params)
out["param_diff"] = max(jax.tree_util.tree_leaves(diff))
out["obs_diff"] = float(jnp.max(jnp.abs(a[2].obs - b[2].obs)))

log = b[2]
flat = lambda x: np.asarray(x).reshape(x.shape[0], -1, *x.shape[3:])
obs, action, next_obs, mask = map(flat, (log.obs, log.action, log.next_obs, log.mask))
cnp = CNP(2, 2, CNPConfig(encoder_hidden=(32,), latent_dim=16, decoder_hidden=(32,), batch_tasks=8, n_targets=8))
data = to_device_dataset(obs, action, next_obs, mask)
cnp_state = CNPTrainer(cnp).init(jax.random.PRNGKey(2), fit_normalizer(obs, action, next_obs, mask))
s1, m1 = jax.jit(CNPTrainer(cnp).step)(cnp_state, jax.random.PRNGKey(3), data)
s4, m4 = jax.jit(CNPTrainer(cnp, mesh).step)(cnp_state, jax.random.PRNGKey(3), data)
out["cnp_loss_diff"] = abs(float(m1["loss"]) - float(m4["loss"]))

targets = env.task_params(jnp.arange(0, 4000, 500))  # 8 target tasks
eval_cfg = EvalConfig(n_adaptation_rollouts=3, n_eval_rollouts=2, n_seeds=1)
run = lambda m: jax.jit(Evaluator(env, cfg, cnp, eval_cfg, m).evaluate_tasks)
e1 = run(None)(b[0].params, s1.model, targets, jax.random.PRNGKey(4))
e4 = run(mesh)(b[0].params, s1.model, targets, jax.random.PRNGKey(4))
out["eval_shards"] = len(e4.returns["ORACLE"].addressable_shards)
out["eval_replicated"] = e4.returns["ORACLE"].sharding.is_fully_replicated
out["eval_diff"] = max(float(jnp.max(jnp.abs(e1.returns[k] - e4.returns[k]))) for k in e1.returns)
print(json.dumps(out))
"""


@pytest.mark.slow
def test_task_axis_is_sharded_and_matches_one_device():
    result = subprocess.run(
        [sys.executable, "-c", SHARDED_STEP],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=subprocess_env(4, optimised=False),
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["mesh"] == 4
    assert not out["log_replicated"] and out["log_shards"] == [[2, 8, 10, 2]] * 4  # 8 tasks / 4
    assert out["param_diff"] < 1e-4 and out["obs_diff"] < 1e-5  # float32, re-ordered sums
    assert out["cnp_loss_diff"] < 1e-4
    assert not out["eval_replicated"] and out["eval_shards"] == 4
    assert out["eval_diff"] < 1e-3


TINY = [
    "--preset",
    "quick",
    "--norml.n-iterations",
    "20",
    "--meta-chunk-iterations",
    "10",
    "--norml.tasks-per-iteration",
    "8",
    "--cnp.n-steps",
    "100",
    "--cnp.steps-per-chunk",
    "50",
    "--eval.n-seeds",
    "2",
    "--eval.n-eval-rollouts",
    "4",
    "--prng-impl",
    "threefry2x32",
    "--seeds",
    "2",
]


@pytest.mark.slow
def test_two_seed_quick_run_on_four_devices_matches_one(tmp_path):
    """Same results within float tolerance: NoRML metrics to 1e-3 relative, every method's mean
    to 1% (the CNP's sampled rollouts amplify the last bits of a re-ordered reduction); two
    seeds trained together, each with its own dataset, aggregated with a confidence interval.
    Both runs compile with XLA's optimisations on: 20 iterations of training amplify a re-ordered
    sum further, and the tolerances were set at that level."""
    runs = {}
    for name, devices in (("one", 1), ("four", 4)):
        env = subprocess_env(devices, optimised=True)
        out = tmp_path / name
        result = subprocess.run(
            [sys.executable, "-m", "experiments.point", *TINY, "--out", str(out)],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=env,
            timeout=600,
        )
        assert result.returncode == 0, result.stderr[-3000:]
        runs[name] = out
    assert "on 4 device(s)" in (runs["four"] / "logs" / "run.log").read_text()
    history = lambda p: [
        json.loads(line) for line in (p / "logs" / "meta_train.jsonl").read_text().splitlines()
    ]
    assert history(runs["one"]) and len(history(runs["one"])) == len(history(runs["four"]))
    for a, b in zip(history(runs["one"]), history(runs["four"]), strict=True):
        assert abs(a["post_update_return"] - b["post_update_return"]) <= 1e-3 * abs(a["post_update_return"])
    rows = lambda p: json.loads((p / "results.json").read_text())["rows"]
    assert rows(runs["one"]) and len(rows(runs["one"])) == len(rows(runs["four"]))
    for a, b in zip(rows(runs["one"]), rows(runs["four"]), strict=True):
        assert a["method"] == b["method"]
        assert abs(a["mean"] - b["mean"]) <= 0.01 * abs(a["mean"]), (a["method"], a["mean"], b["mean"])
        assert b["n_train_seeds"] == 2 and len(b["mean_ci95"]) == 2 and b["n_seeds"] == 4
        low, high = b["mean_ci95"]
        assert low <= b["mean"] <= high
    seed_meta = [
        json.loads((runs["four"] / "dataset" / f"seed_{s}" / "meta.json").read_text()) for s in (0, 1)
    ]
    assert all(m["complete"] and m["n_batches"] == 20 * 8 for m in seed_meta)
    assert seed_meta[0]["shards"][0]["sha256"] != seed_meta[1]["shards"][0]["sha256"]
