"""The extrapolation probe: theta_0 rebuilt as meta-training started, the extrapolated policies,
the cart-pole's local gains, and ``python -m experiments.probe`` on a tiny finished run."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shared_run import copy_run

from experiments import probe as probe_cli
from mwcnp_jax.envs.cartpole import CartpoleEnv
from mwcnp_jax.envs.point import PointEnv
from mwcnp_jax.norml import REFERENCE_CONFIGS, init_meta_params
from mwcnp_jax.probe import (
    extrapolate,
    initial_policies,
    local_gains,
    probe,
    probe_policies,
    probe_task_indices,
)
from mwcnp_jax.runs import Run, load_run


@pytest.fixture
def run_copy(point_run, tmp_path):
    """A writable copy of the shared tiny run (training seeds 0 and 1; tests/shared_run.py)."""
    return copy_run(point_run, tmp_path / "run")


def _close(a, b, atol=1e-6):
    return all(
        jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x, y: np.allclose(x, y, atol=atol), a, b))
    )


def test_rebuilt_theta_0_gives_the_logged_distances_moved(point_run):
    """``moved_rms`` / ``moved_max`` of each seed's last logged row are theta - theta_0 with the
    theta_0 meta-training used; the rebuilt one gives the same, and results.md shows them. Another
    training seed or another PRNG rebuilds other parameters, which the logged distances refuse."""
    run = load_run(point_run)
    assert run.config["prng_impl"] == "threefry2x32"  # the experiments' default
    rows = [json.loads(line) for line in (point_run / "logs" / "meta_train.jsonl").read_text().splitlines()]
    last_iteration = max(r["iteration"] for r in rows if "iteration" in r)
    last = {r["seed"]: r for r in rows if r.get("iteration") == last_iteration}
    from mwcnp_jax.diagnostics import flat_groups

    def moved(seeds, prng_impl="threefry2x32"):
        initial = _rebuilt(run, prng_impl, seeds)
        delta = jax.tree_util.tree_map(np.subtract, run.meta_params.policy, initial)
        return flat_groups(delta, batch_dims=1)

    def matches_log(groups):
        return all(
            np.isclose(np.sqrt(np.mean(values[i] ** 2)), last[seed][f"moved_rms/{group}"], rtol=1e-4)
            and np.isclose(np.max(np.abs(values[i])), last[seed][f"moved_max/{group}"], rtol=1e-4)
            for i, seed in enumerate((0, 1))
            for group, values in groups.items()
        )

    groups = moved((0, 1))
    assert set(groups) == {"layer_0", "layer_1", "layer_2", "log_std"}
    assert all(np.sqrt(np.mean(v**2)) > 1e-4 for v in groups.values())  # theta moved
    assert matches_log(groups)
    assert not matches_log(moved((1, 2))) and not matches_log(moved((0, 1), "rbg"))  # the check can fail
    table = (point_run / "results.md").read_text()
    assert "Convergence (logs/meta_train.jsonl" in table
    assert f"seed 1 (iteration {last_iteration}): layer_0" in table
    assert "Offset: OFFSET - PRE (1-rollout)" in table


def _rebuilt(run, prng_impl, seeds):
    from experiments.cli import default_prng

    with default_prng(prng_impl):
        return jax.device_get(initial_policies(run.env, run.norml, run.cnp.cfg, seeds))


def test_extrapolation_along_the_meta_update():
    initial = {"a": jnp.array([1.0, 2.0]), "b": {"c": jnp.array(0.5)}}
    trained = {"a": jnp.array([2.0, 0.0]), "b": {"c": jnp.array(1.5)}}
    offset = {"a": jnp.array([0.1, 0.1]), "b": {"c": jnp.array(-1.0)}}
    assert _close(extrapolate(initial, trained, 1.0), trained)
    assert _close(extrapolate(initial, trained, 0.0), initial)
    assert _close(
        extrapolate(initial, trained, 3.0), {"a": jnp.array([4.0, -4.0]), "b": {"c": jnp.array(3.5)}}
    )
    stacked = probe_policies(initial, trained, offset, (1.0, 2.0))
    assert stacked["a"].shape == (3, 2)
    assert np.allclose(stacked["a"][1], [3.0, -2.0]) and np.allclose(stacked["a"][2], [2.1, 0.1])
    assert np.allclose(stacked["b"]["c"], [1.5, 2.5, 0.5])


def test_probe_tasks_are_spread_over_the_targets():
    assert probe_task_indices(10, 5).tolist() == [0, 2, 4, 7, 9]
    assert probe_task_indices(3, 5).tolist() == [0, 1, 2]
    assert probe_task_indices(100, 1).tolist() == [0]


def test_nominal_observation_is_the_upright_state_as_the_policy_sees_it():
    assert PointEnv().nominal_observation() is None
    assert np.array_equal(CartpoleEnv().nominal_observation(), [0.0, 0.0, 0.0, 0.0])
    assert np.array_equal(CartpoleEnv(observation="reference").nominal_observation(), [0.0, -1.0, 0.0, -1.0])


def test_local_gains_are_the_jacobian_of_the_mean_action():
    env = CartpoleEnv(observation="reference")
    cfg = REFERENCE_CONFIGS["cartpole_norml"]
    policy = init_meta_params(jax.random.PRNGKey(0), env, cfg).policy
    obs = env.nominal_observation()
    gains = np.asarray(local_gains(env, cfg, policy, obs))
    assert gains.shape == (1, 4)
    from mwcnp_jax.norml import make_networks

    mean = lambda o: np.asarray(make_networks(env, cfg).policy.apply(policy, o)[0], np.float64)
    eps = 1e-2
    numeric = [(mean(obs.at[i].add(eps)) - mean(obs.at[i].add(-eps))) / (2 * eps) for i in range(4)]
    assert np.allclose(gains[0], np.concatenate(numeric), atol=1e-3)
    assert np.abs(gains).max() > 1e-3  # not trivially zero


def test_probe_of_a_cartpole_run_scores_every_policy_and_reads_its_gains():
    """A hand-built two-seed run: theta = theta_0 + d, so k = 0 is theta_0 and the k rows differ."""
    env = CartpoleEnv(observation="reference", horizon=30, n_target_tasks=4)
    cfg = REFERENCE_CONFIGS["cartpole_norml"]
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    initial = jax.tree_util.tree_map(
        lambda *x: jnp.stack(x), *[init_meta_params(k, env, cfg).policy for k in keys[:2]]
    )
    params = jax.tree_util.tree_map(
        lambda *x: jnp.stack(x), *[init_meta_params(k, env, cfg) for k in keys[2:]]
    )
    run = Run(env, {"seed": 7, "seeds": 2}, cfg, params, None, None, None)
    record = probe(run, "post_update_return", initial, [1], (0.0, 1.0, 2.0), n_tasks=3, n_rollouts=2)
    assert record["train_seeds"] == [8] and record["target_task_ids"] == [625, 3125, 4375]
    assert [r["policy"] for r in record["rows"]] == ["k = 0", "k = 1", "k = 2", "theta + e"]
    assert all(np.shape(r["per_task"]) == (1, 3) for r in record["rows"])
    assert set(record["versus_k1"]["8"]) == {"k = 0", "k = 2", "theta + e"}
    # the offset is zero here, so theta + e scores as theta (the same keys)
    assert record["rows"][3]["per_task"] == record["rows"][1]["per_task"]
    assert record["rows"][0]["per_task"] != record["rows"][1]["per_task"]
    gains = np.asarray(record["gains"]["meta_policy"])
    seed_1 = jax.tree_util.tree_map(lambda x: x[1], params.policy)
    assert gains.shape == (1, 1, 4)
    assert np.allclose(gains[0], local_gains(env, cfg, seed_1, env.nominal_observation()), atol=1e-6)
    with pytest.raises(ValueError, match="include 1"):
        probe(run, "post_update_return", initial, [0], (1.5, 2.0))
    with pytest.raises(ValueError, match="must differ"):
        probe(run, "post_update_return", initial, [0], (1.0, 2.0, 2.0))


def test_probe_command_on_a_finished_run_writes_its_table(run_copy, capsys):
    probe_cli.main([str(run_copy), "--scales", "1", "2", "--tasks", "3", "--rollouts", "2", "--seeds", "1"])
    printed = capsys.readouterr().out
    record = json.loads((run_copy / "probe" / "probe.json").read_text())
    assert (run_copy / "probe" / "probe.md").read_text().rstrip() in printed
    assert record["metric"] == "post_update_loss" and record["train_seeds"] == [1]
    assert record["gains"] is None and "Local gains" not in printed
    loss = {r["policy"]: r["per_train_seed"][0] for r in record["rows"]}
    assert set(loss) == {"k = 1", "k = 2", "theta + e"} and all(v > 0 for v in loss.values())
    assert loss["k = 2"] != loss["k = 1"]  # theta moved from theta_0 in this run
    assert "| k = 2 |" in printed and "Stopped short:" in printed


@pytest.mark.parametrize(
    ("args", "status", "message"),
    [
        (["{missing}"], 1, "cannot read the config of run"),
        (["{run}", "--seeds", "9"], 2, "--seeds 9: run"),
        (["{run}", "--scales", "2", "3"], 2, "must include 1"),
        (["{run}", "--backend", "mujoco"], 2, "single physics engine"),
        (["{run}", "--tasks", "0"], 2, "must be positive"),
    ],
)
def test_probe_command_refuses_bad_input_in_one_line(point_run, tmp_path, capsys, args, status, message):
    argv = [a.format(run=point_run, missing=tmp_path / "nowhere") for a in args]
    with pytest.raises(SystemExit) as exit_:
        probe_cli.main(argv)
    assert exit_.value.code == status
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("error: ") and message in last
