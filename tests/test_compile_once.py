"""Each jitted entry point traces once across repeated calls with new values."""

import jax
import jax.numpy as jnp
import pytest

from mwcnp_jax.adapt import EvalConfig, Evaluator
from mwcnp_jax.cnp import CNP, CNPConfig, CNPTrainer, fit_normalizer, to_device_dataset


def counted(fn):
    count = {"traces": 0}

    def wrapped(*args):
        count["traces"] += 1
        return fn(*args)

    return wrapped, count


@pytest.mark.slow
def test_meta_train_chunk_traces_once(point_trainer):
    run, count = counted(lambda s, k: point_trainer.run(s, k, 2))
    run = jax.jit(run)
    state = point_trainer.init(jax.random.PRNGKey(0))
    for i in range(3):
        state, _, _ = run(state, jax.random.PRNGKey(i))
    assert count["traces"] == 1 and int(state.iteration) == 6


@pytest.mark.slow
def test_cnp_chunk_and_evaluation_trace_once(point_env, tiny_norml, trained_state):
    state, _, log = trained_state
    flat = lambda x: x.reshape(-1, x.shape[2] * x.shape[3], *x.shape[4:])
    obs, action, next_obs, mask = map(flat, (log.obs, log.action, log.next_obs, log.mask))
    cnp_cfg = CNPConfig(encoder_hidden=(32,), latent_dim=16, decoder_hidden=(32,), batch_tasks=4, n_targets=4)
    cnp = CNP(2, 2, cnp_cfg)
    trainer = CNPTrainer(cnp)
    data = to_device_dataset(obs, action, next_obs, mask)
    cnp_state = trainer.init(jax.random.PRNGKey(0), fit_normalizer(obs, action, next_obs, mask))
    run, count = counted(lambda s, k, d: trainer.run(s, k, d, 3))
    run = jax.jit(run)
    for i in range(3):
        cnp_state, _ = run(cnp_state, jax.random.PRNGKey(i), data)
    assert count["traces"] == 1

    eval_cfg = EvalConfig(n_adaptation_rollouts=3, n_eval_rollouts=2, n_seeds=1)
    targets = point_env.task_params(jnp.array([0, 500]))
    evaluator = Evaluator(point_env, tiny_norml, cnp, eval_cfg)
    hash(evaluator)  # static settings only: a traced value in a field would be unhashable
    evaluate, count = counted(evaluator.evaluate_tasks)
    evaluate = jax.jit(evaluate)
    for i, n_context in enumerate((3, 10)):  # the context size is an argument, not a setting
        result = evaluate(state.params, cnp_state.model, targets, jax.random.PRNGKey(i), jnp.int32(n_context))
    assert count["traces"] == 1
    assert result.returns["MWCNP"].shape == (2, 1)
