"""The evaluation sizes its task batches to the free memory (a fake budget here) and, on an
out-of-memory error, goes on with smaller ones; the results stay those of one call (threefry)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest
from test_adapt import (
    CNP_CFG,
    EVAL,
    DivergingLineEnv,
    assert_trees_close,
    evaluate_line,
    line_models,
    staged_evaluation,
)

from mwcnp_jax import memory
from mwcnp_jax.experiment import evaluate as evaluation
from mwcnp_jax.experiment.batch_sizing import batch_size_candidates, fitting_batch_size, smaller_batch_size
from mwcnp_jax.experiment.evaluate import batch_evaluator
from mwcnp_jax.experiment.stages import Stage
from mwcnp_jax.experiment.state import seed_keys


def test_batch_size_candidates_split_the_tasks_evenly_from_the_largest():
    assert batch_size_candidates(100, 25)[:8] == [25, 20, 17, 15, 13, 12, 10, 9]
    assert batch_size_candidates(100, 25)[-3:] == [3, 2, 1]
    assert batch_size_candidates(10, 25) == [10, 5, 4, 3, 2, 1]
    assert batch_size_candidates(3, 0) == [3, 2, 1]
    assert batch_size_candidates(30, 25)[:2] == [25, 15]  # the asked size first, as before
    assert smaller_batch_size(100, 25) == 12
    assert smaller_batch_size(3, 0) == 1
    assert smaller_batch_size(2, 2) == 1
    assert smaller_batch_size(1, 1) is None


def needed(size: int) -> int:
    cfg, params, model = line_models()
    evaluate = batch_evaluator(DivergingLineEnv(), cfg, CNP_CFG, EVAL, 1, None, True)
    keys = seed_keys((0,), Stage.EVALUATE)
    compiled = evaluate.lower(params, model, keys, 0, jnp.zeros(size, jnp.int32), 0).compile()
    return memory.needed_bytes(compiled, jax.devices())


@pytest.mark.slow
def test_a_fake_budget_shrinks_the_batches_and_keeps_the_results(tmp_path, monkeypatch):
    two, three = needed(2), needed(3)
    assert two < three
    monkeypatch.setenv(memory.FREE_BYTES_ENV, str(int((two + three) / 2 / 0.9)))
    sized = evaluate_line(0, store=tmp_path, identity={"run": 1})
    names = sorted(path.name for path in tmp_path.iterdir())
    assert names == [f"{s}_tasks_{t}.ckpt" for s in ("two", "whole") for t in ("0-1", "2-2")]
    assert_trees_close(sized, staged_evaluation(0))
    monkeypatch.setenv(memory.FREE_BYTES_ENV, str(10**12))
    assert fitting_batch_size(*sizing_args(), 3, 0) == 0  # all in one call, as asked


def sizing_args():
    cfg, params, model = line_models()
    evaluate = batch_evaluator(DivergingLineEnv(), cfg, CNP_CFG, EVAL, 1, None, True)
    return evaluate, (params, model, seed_keys((0,), Stage.EVALUATE))


class RunsOutOfMemoryAbove:
    """A batch evaluator that fails as XLA does when out of memory for batches above ``limit``."""

    def __init__(self, evaluate, limit: int, message: str):
        self.evaluate, self.limit, self.message, self.sizes = evaluate, limit, message, []
        self.lower = evaluate.lower

    def __call__(self, *args):
        self.sizes.append(args[4].shape[0])
        if args[4].shape[0] > self.limit:
            raise jax.errors.JaxRuntimeError(self.message)
        return self.evaluate(*args)


@pytest.mark.slow
def test_out_of_memory_goes_on_with_smaller_batches(tmp_path, monkeypatch):
    made = []

    def failing_evaluator(*args, **kwargs):
        made.append(
            RunsOutOfMemoryAbove(batch_evaluator(*args, **kwargs), 1, "RESOURCE_EXHAUSTED: Out of memory")
        )
        return made[-1]

    monkeypatch.setattr(evaluation, "batch_evaluator", failing_evaluator)
    monkeypatch.setenv(memory.FREE_BYTES_ENV, str(10**12))
    result = evaluate_line(0, store=tmp_path, identity={"run": 1})
    assert made[0].sizes[0] == 3 and set(made[0].sizes[1:]) == {1}
    assert_trees_close(result, staged_evaluation(0))
    assert len(list(tmp_path.glob("whole_tasks_*.ckpt"))) == 3


@pytest.mark.slow
def test_another_runtime_error_is_not_taken_for_lack_of_memory(monkeypatch):
    def failing_evaluator(*args, **kwargs):
        return RunsOutOfMemoryAbove(batch_evaluator(*args, **kwargs), 1, "INTERNAL: something else")

    monkeypatch.setattr(evaluation, "batch_evaluator", failing_evaluator)
    monkeypatch.setenv(memory.FREE_BYTES_ENV, str(10**12))
    with pytest.raises(jax.errors.JaxRuntimeError, match="INTERNAL"):
        evaluate_line(0)


def test_the_fake_budget_must_be_an_integer(monkeypatch):
    monkeypatch.setenv(memory.FREE_BYTES_ENV, "lots")
    with pytest.raises(
        ValueError, match="^MWCNP_JAX_FREE_BYTES must be an integer number of bytes, got 'lots'$"
    ):
        memory.available_bytes(jax.devices())
    monkeypatch.setenv(memory.FREE_BYTES_ENV, "123")
    assert memory.available_bytes(jax.devices()) == 123
