"""adapt.Evaluator on a cheap synthetic environment: what each method's policy is made from."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from mwcnp_jax import methods, provenance
from mwcnp_jax.adapt import EvalConfig, Evaluator
from mwcnp_jax.checkpoint import read_checkpoint_meta, save_checkpoint
from mwcnp_jax.cnp import CNP, CNPConfig, Normalizer
from mwcnp_jax.config import ExperimentSpec, Setting
from mwcnp_jax.envs.base import Environment, StepResult
from mwcnp_jax.experiment.evaluate import evaluate
from mwcnp_jax.experiment.store import EvaluationStore
from mwcnp_jax.norml import MetaTrainer, NormlConfig, init_meta_params, inner_update, make_networks
from mwcnp_jax.pipeline import (
    PhysicsDivergedError,
    check_physics,
    models_digest,
    task_batches,
)
from mwcnp_jax.results.record import results_record
from mwcnp_jax.results.tables import markdown_table


@struct.dataclass
class LineParams:
    gain: jax.Array  # [] the hidden task parameter: how far an action moves the point


@dataclasses.dataclass(frozen=True)
class LineEnv(Environment):
    """A point on a line: ``x' = x + gain * clip(a, -1, 1)``, reward ``-|x'|``, no termination."""

    name: str = "line"
    obs_dim: int = 1
    act_dim: int = 1
    horizon: int = 6

    @property
    def n_tasks(self) -> int:
        return 8

    @property
    def target_task_ids(self) -> tuple[int, ...]:
        return (0, 4)

    def task_params(self, task_ids):
        return LineParams(gain=jnp.asarray(task_ids, jnp.float32) / 4.0 - 1.0)

    def reset(self, key, params):
        x = jax.random.uniform(key, (1,), jnp.float32, -0.1, 0.1)
        return x, x

    def step(self, key, state, action, params):
        x = state + params.gain * jnp.clip(action, -1.0, 1.0)
        return StepResult(x, x, self.reward_from_obs(state, action, x), self.done_from_obs(x))

    def reward_from_obs(self, obs, action, next_obs):
        return -jnp.abs(next_obs[..., 0])

    def done_from_obs(self, next_obs):
        return jnp.zeros(next_obs.shape[:-1], bool)

    def describe_tasks(self, params):
        return params.gain


ENV = LineEnv()
EVAL = EvalConfig(n_adaptation_rollouts=3, n_eval_rollouts=2, n_seeds=1, n_kept_imagined=2)
CNP_CFG = CNPConfig(encoder_hidden=(8,), latent_dim=4, decoder_hidden=(8,), batch_tasks=2, n_targets=2)


def setup(variant: str = "norml"):
    cfg = NormlConfig(variant=variant, policy_hidden=(8,), advantage_hidden=(8,), inner_lr=0.5)
    params = init_meta_params(jax.random.PRNGKey(0), ENV, cfg)
    params = params.replace(offset=jax.tree_util.tree_map(lambda x: jnp.full_like(x, 0.01), params.offset))
    cnp = CNP(1, 1, CNP_CFG)
    model = cnp.init(jax.random.PRNGKey(1), Normalizer.identity(1, 1))
    evaluator = Evaluator(ENV, cfg, cnp, EVAL)
    task = jax.tree_util.tree_map(lambda x: x[0], ENV.task_params(jnp.array([7])))
    return cfg, params, model, evaluator, task


def assert_trees_close(a, b, **tol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(x, y, **(tol or {"rtol": 1e-5, "atol": 1e-6}))


def trees_differ(a, b) -> bool:
    return any(
        not np.allclose(x, y)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    )


KEY = jax.random.PRNGKey(7)


@functools.cache
def adapted(n_context):
    """Every method's policy and the adaptation data with context ``n_context``, computed once."""
    cfg, params, model, evaluator, task = setup()
    adapt = jax.jit(functools.partial(evaluator.adapt, n_context=n_context))
    rollouts = jax.jit(functools.partial(evaluator.adaptation_rollouts, n_context=n_context))
    return cfg, params, adapt(params, model, task, KEY).policies, rollouts(params, model, task, KEY)


@functools.cache
def inner_step(cfg: NormlConfig):
    """The inner update from theta as a jitted ``batch [R, T] -> policy``."""
    params = setup(cfg.variant)[1]
    return jax.jit(lambda batch: inner_update(make_networks(ENV, cfg), cfg, params, batch, ENV.horizon))


@pytest.mark.parametrize("n_context", [None, pytest.param(2, marks=pytest.mark.slow)])
def test_each_method_adapts_from_its_own_data(n_context):
    cfg, params, got, (real, one_real, imagined, _) = adapted(n_context)
    step = inner_step(cfg)
    assert_trees_close(got["PRE"], params.policy)  # theta
    assert_trees_close(
        got["OFFSET"], jax.tree_util.tree_map(jnp.add, params.policy, params.offset)
    )  # theta + e
    assert_trees_close(got["NORML-1"], step(one_real))
    assert_trees_close(got["ORACLE"], step(real))
    mixed = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), one_real, imagined)
    assert_trees_close(got["MWCNP"], step(mixed))
    assert imagined.obs.shape[0] == EVAL.n_adaptation_rollouts - 1
    assert trees_differ(got["NORML-1"], got["ORACLE"]) and trees_differ(got["NORML-1"], got["PRE"])


def test_context_truncation_keeps_only_the_first_transitions():
    _, _, whole, (_, one_full, _, latent_full) = adapted(None)
    _, _, cut, (_, one_cut, _, latent_cut) = adapted(2)
    assert int(one_full.mask.sum()) == ENV.horizon and int(one_cut.mask.sum()) == 2
    np.testing.assert_array_equal(one_cut.mask[0], jnp.arange(ENV.horizon) < 2)
    np.testing.assert_array_equal(one_cut.obs, one_full.obs)  # same rollout, only the mask is cut
    assert trees_differ(latent_cut, latent_full)  # the CNP reads only the kept transitions
    assert trees_differ(cut["NORML-1"], whole["NORML-1"])
    assert_trees_close(cut["ORACLE"], whole["ORACLE"])  # ORACLE always reads the full real rollouts


def test_padding_the_adaptation_batch_has_no_effect():
    cfg, _, _, (_, one_real, _, _) = adapted(None)
    step = inner_step(cfg)
    padded = methods.pad_rollouts(one_real, EVAL.n_adaptation_rollouts)
    assert padded.obs.shape[0] == EVAL.n_adaptation_rollouts and not bool(padded.mask[1:].any())
    assert_trees_close(step(padded), step(one_real))


def test_dr_has_no_offset_and_does_not_adapt():
    _, params, model, evaluator, task = setup(variant="dr")
    got = jax.jit(evaluator.adapt)(params, model, task, jax.random.PRNGKey(7)).policies
    assert set(got) == set(methods.names())
    for method in methods.names():
        assert_trees_close(got[method], params.policy)


@dataclasses.dataclass(frozen=True)
class DivergingLineEnv(LineEnv):
    """Three target tasks; counts a step as diverged whenever the point ends right of the origin
    (the count changes no rollout)."""

    @property
    def target_task_ids(self) -> tuple[int, ...]:
        return (0, 4, 7)

    def diverged(self, obs, reward, next_obs, done):
        return next_obs[..., 0] > 0


SETTINGS = (Setting("whole"), Setting("two", 2))
SPEC = ExperimentSpec(metric="post_update_return", settings=SETTINGS, paper={}, figures=())


def line_models():
    """``(config, meta-parameters, CNP model)`` of one training seed (a leading seed axis)."""
    cfg, params, model, _, _ = setup()
    stack = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)
    return cfg, stack(params), stack(model)


def evaluate_line(per_batch: int, keep_rollouts: bool = True, store=None, identity=None):
    """The evaluations of ``evaluate`` of one training seed on :class:`DivergingLineEnv`, its
    batches stored in folder ``store`` under ``identity`` where given."""
    cfg, params, model = line_models()
    eval_cfg = dataclasses.replace(EVAL, tasks_per_batch=per_batch)
    batches = None if store is None else EvaluationStore(store, identity)
    args = (DivergingLineEnv(), cfg, CNP_CFG, eval_cfg, params, model, SETTINGS, (0,))
    return evaluate(*args, keep_rollouts=keep_rollouts, store=batches).evaluations


@functools.cache
def staged_evaluation(per_batch: int):
    """:func:`evaluate_line` without a store, computed once."""
    return evaluate_line(per_batch)


def test_task_batches_cover_every_target_once():
    listed = lambda *args: (lambda size, batches: (size, [b.tolist() for b in batches]))(*task_batches(*args))
    assert listed(5, 2) == (2, [[0, 1], [2, 3], [4]])
    assert listed(3, 0) == (3, [[0, 1, 2]])
    assert listed(3, 10) == (3, [[0, 1, 2]])
    assert listed(10, 25, 4) == (12, [list(range(10))])  # padded so that 4 devices shard evenly
    assert listed(10, 3, 4) == (4, [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9]])


@pytest.mark.slow
def test_evaluation_in_batches_of_target_tasks_matches_one_call():
    """With threefry keys, evaluating the targets in padded batches draws what one call draws."""
    whole, batched = staged_evaluation(0), staged_evaluation(2)  # batches of 2: the last one padded
    for setting in SETTINGS:
        assert np.shape(whole[setting.name].returns["PRE"]) == (1, 3, EVAL.n_seeds)
    assert_trees_close(batched, whole)


@pytest.mark.slow
@pytest.mark.parametrize("impl", ["threefry2x32", "rbg"])
def test_a_task_draws_the_same_in_any_batch_under_the_default_prng(impl):
    """Target tasks 1-2 evaluated in a batch of their own (padded to 4, as for 4 devices) get the
    numbers they get in the batch of all three under the experiments' default PRNG; under ``rbg``,
    which draws a vmapped batch from its first key, they do not (why the default is threefry2x32)."""
    from experiments.cli import default_prng
    from mwcnp_jax.config import ExperimentConfig
    from mwcnp_jax.pipeline import batch_evaluator

    assert ExperimentConfig.__dataclass_fields__["prng_impl"].default == "threefry2x32"
    env = DivergingLineEnv()
    ids = np.asarray(env.target_task_ids)
    with default_prng(impl):
        cfg, params, model = line_models()
        evaluate = batch_evaluator(env, cfg, CNP_CFG, EVAL, 1, keep_rollouts=False)
        keys = jnp.stack([jax.random.PRNGKey(3)])
        whole = evaluate(params, model, keys, 2, jnp.asarray(ids), 0).returns
        part = evaluate(params, model, keys, 2, jnp.asarray(np.resize(ids[1:], 4)), 1).returns
    whole = {m: np.asarray(r)[:, 1:] for m, r in whole.items()}
    part = {m: np.asarray(r)[:, : len(ids) - 1] for m, r in part.items()}
    same = all(np.allclose(whole[m], part[m], rtol=1e-6, atol=1e-7) for m in methods.names())
    assert same == (impl == "threefry2x32"), {m: (whole[m], part[m]) for m in ("PRE", "MWCNP")}


@pytest.mark.slow
def test_an_evaluation_resumes_from_the_batches_it_stored(tmp_path):
    """Batches saved with matching metadata are loaded; others (another identity, an unreadable
    file) are computed again; without a store or rollouts the returns are the same."""
    whole = staged_evaluation(2)
    stored = evaluate_line(2, store=tmp_path, identity={"run": 1})
    assert_trees_close(stored, whole)  # storing changes nothing
    names = sorted(path.name for path in tmp_path.iterdir())
    assert names == [f"{s}_tasks_{t}.ckpt" for s in ("two", "whole") for t in ("0-1", "2-2")]
    models = models_digest(*line_models()[1:])
    computed = EvaluationStore(tmp_path, {"run": 1}).computed(models)
    here = {"git": provenance.git_commit(), "device": jax.devices()[0].device_kind}
    assert len(computed) == 4 and all(c.pop("seconds") > 0 and c == here for c in computed)
    assert EvaluationStore(tmp_path, {"run": 2}).computed(models) == []
    assert EvaluationStore(tmp_path, {"run": 1}).computed("other models") == []

    def mark(name, first, last, meta_change=None):  # a batch whose returns tell it was loaded
        part = jax.tree_util.tree_map(lambda x: x[:, first : last + 1], whole[name])
        marked = part._replace(returns={m: v + 1000.0 for m, v in part.returns.items()})
        path = tmp_path / f"{name}_tasks_{first}-{last}.ckpt"
        save_checkpoint(path, marked, {**read_checkpoint_meta(path), **(meta_change or {})})

    elsewhere = {"git": None, "device": "another machine", "seconds": 9.0}
    mark("whole", 2, 2, {"computed": elsewhere})  # what computed a batch is not what it must match
    mark("whole", 0, 1, {"identity": {"run": 2}})  # computed by another run
    (tmp_path / "two_tasks_0-1.ckpt").write_bytes(b"not a checkpoint")
    resumed = evaluate_line(2, store=tmp_path, identity={"run": 1})
    for method in methods.names():
        np.testing.assert_allclose(
            resumed["whole"].returns[method][:, 2], whole["whole"].returns[method][:, 2] + 1000
        )
        np.testing.assert_allclose(
            resumed["whole"].returns[method][:, :2], whole["whole"].returns[method][:, :2]
        )
    assert_trees_close(resumed["two"], whole["two"])  # the unreadable batch is computed again
    computed = EvaluationStore(tmp_path, {"run": 1}).computed(models)
    assert len(computed) == 4 and computed.count(elsewhere) == 1

    summary = evaluate_line(2, keep_rollouts=False)
    assert (
        summary["whole"].real is None
        and summary["whole"].imagined is None
        and summary["two"].evaluated is None
    )
    assert_trees_close(summary["whole"].returns, whole["whole"].returns)
    assert_trees_close(summary["two"].physics, whole["two"].physics)


@pytest.mark.slow
def test_diverged_steps_are_counted_flagged_and_fail_the_run(tmp_path):
    env = DivergingLineEnv()
    evaluations = staged_evaluation(0)
    record = results_record(env, SPEC, evaluations, [], [{"chunk": 0, "diverged_steps": 0, "real_steps": 9}])
    rows = {(row["setting"], row["method"]): row for row in record["rows"]}
    per_row_steps = len(env.target_task_ids) * EVAL.n_seeds * EVAL.n_eval_rollouts * env.horizon
    assert all(row["real_steps"] == per_row_steps for row in rows.values())  # no step terminates
    assert any(0 < row["diverged_steps"] < per_row_steps for row in rows.values())
    physics = record["physics"]
    assert physics["meta_train"] == {"diverged": 0, "steps": 9, "fraction": 0.0}
    assert physics["evaluation"]["diverged"] >= sum(row["diverged_steps"] for row in rows.values())
    assert "**Physics diverged**" in markdown_table(record, SPEC)
    with pytest.raises(PhysicsDivergedError, match="real evaluation steps"):
        check_physics(physics, 1e-3, tmp_path)
    check_physics(physics, 1.0, tmp_path)  # within the allowed share: logged, not raised
    older = results_record(env, SPEC, evaluations, [], None)  # logs without the meta-train count
    assert older["physics"]["meta_train"] is None


def test_a_method_added_to_the_registry_is_evaluated_and_tabled(monkeypatch):
    """Adding a method is one registry row: a copy of PRE under another name is evaluated beside
    the others (PRE's returns exactly: the same policy and evaluation keys) and gets its rows in
    the results record and its table, in the registry's order."""
    copy = dataclasses.replace(methods.by_name("PRE"), name="PRE-COPY", style=methods.Style("k", "+", 6))
    monkeypatch.setattr(methods, "METHODS", (*methods.METHODS, copy))
    evaluations = evaluate_line(0, keep_rollouts=False)
    for setting in SETTINGS:
        returns = evaluations[setting.name].returns
        np.testing.assert_array_equal(returns["PRE-COPY"], returns["PRE"])
    record = results_record(DivergingLineEnv(), SPEC, evaluations, [])
    assert [row["method"] for row in record["rows"]] == [*methods.names()] * len(SETTINGS)
    table = markdown_table(record, SPEC)
    assert all(f"| {setting.name} | PRE-COPY |" in table for setting in SETTINGS)


def test_environments_without_a_guard_report_no_divergence():
    obs = jnp.zeros((2, 3, 1))
    assert not LineEnv().diverged(obs, jnp.zeros((2, 3)), obs, jnp.ones((2, 3), bool)).any()


@pytest.mark.slow
def test_meta_training_counts_diverged_and_real_steps():
    cfg = NormlConfig(policy_hidden=(8,), advantage_hidden=(8,), tasks_per_iteration=2, rollouts_per_task=3)
    trainer = MetaTrainer(DivergingLineEnv(), cfg)
    _, metrics, _ = jax.jit(trainer.step)(trainer.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1))
    steps = 2 * cfg.tasks_per_iteration * cfg.rollouts_per_task * LineEnv().horizon
    assert int(metrics["real_steps"]) == steps
    assert 0 < int(metrics["diverged_steps"]) < steps
