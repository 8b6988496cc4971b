"""The units of mwcnp_jax.experiment with stub stages: the stage table, the chunk loop and its
callbacks, stage checkpoints, the config record, the evaluation store, the share stop as a
status, and the error base. Nothing here compiles a model."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import pkgutil
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mwcnp_jax
from experiments import point
from mwcnp_jax import errors
from mwcnp_jax.checkpoint import save_checkpoint
from mwcnp_jax.config import Setting
from mwcnp_jax.experiment import evaluate as evaluation
from mwcnp_jax.experiment.chunks import ChunkCheckpoint, NumericalFaultError, check_skipped, run_chunks
from mwcnp_jax.experiment.record import (
    ENGINE_FIELDS,
    config_record,
    identity_of_record,
    read_config_record,
    recorded_with_defaults,
    run_identity,
    training_differences,
    training_fields,
)
from mwcnp_jax.experiment.stages import TRAINING_STAGES, Stage, stage_chunks
from mwcnp_jax.experiment.state import seed_keys
from mwcnp_jax.experiment.status import RunResult, RunStatus
from mwcnp_jax.experiment.store import EvaluationStore, stored_evaluation
from mwcnp_jax.io import atomic_write_json

QUICK = point.PRESETS["quick"]


# --- the stage table


def test_the_stage_table_names_each_stage_once_and_counts_its_chunks(tmp_path):
    assert [stage.label for stage in Stage] == ["meta-train", "cnp", "evaluate"]
    assert Stage.META_TRAIN.chunks(QUICK) == QUICK.norml.n_iterations // QUICK.meta_chunk_iterations
    assert Stage.CNP_TRAIN.chunks(QUICK) == QUICK.cnp.n_steps // QUICK.cnp.steps_per_chunk
    assert stage_chunks(QUICK) == {
        "meta.ckpt": Stage.META_TRAIN.chunks(QUICK),
        "cnp.ckpt": Stage.CNP_TRAIN.chunks(QUICK),
    }
    assert Stage.CNP_TRAIN.checkpoint_path(tmp_path) == tmp_path / "checkpoints" / "cnp.ckpt"
    assert Stage.META_TRAIN.log_path(tmp_path) == tmp_path / "logs" / "meta_train.jsonl"
    assert TRAINING_STAGES == (Stage.META_TRAIN, Stage.CNP_TRAIN)
    with pytest.raises(errors.MwcnpError, match="evaluate runs in batches"):
        Stage.EVALUATE.chunks(QUICK)
    with pytest.raises(errors.MwcnpError, match="keeps no checkpoint"):
        Stage.EVALUATE.checkpoint_path(tmp_path)


def test_a_stage_s_keys_are_its_prng_stream_folded_into_the_seed():
    want = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(s), 2) for s in (3, 4)])
    np.testing.assert_array_equal(seed_keys((3, 4), Stage.EVALUATE), want)


# --- the chunk loop


def stub_step(state, chunk):
    """A stage of one number: each chunk adds its index + 1."""
    state = state + chunk + 1
    return state, np.asarray(state), [{"chunk": chunk, "total": state}]


def test_run_chunks_calls_back_after_each_chunk_in_order():
    calls = []
    state, history = run_chunks(
        stub_step,
        0,
        range(0, 3),
        label="stub",
        on_chunk=lambda chunk, host, history: calls.append(("chunk", chunk, int(host), len(history))),
        progress_fn=lambda done, n, history: calls.append(("progress", done, n, len(history))),
        provenance_fn=lambda: {"source": "here"},
    )
    assert state == 6 and [row["total"] for row in history] == [1, 3, 6]
    assert all(row["source"] == "here" and row["seconds"] >= 0 for row in history)
    assert calls == [
        ("chunk", 0, 1, 1),
        ("progress", 1, 3, 1),
        ("chunk", 1, 3, 2),
        ("progress", 2, 3, 2),
        ("chunk", 2, 6, 3),
        ("progress", 3, 3, 3),
    ]


def test_run_chunks_without_provenance_adds_only_the_seconds():
    _, history = run_chunks(
        stub_step, 0, range(1, 2), label="stub", provenance_fn=None, history=[{"step": 0}]
    )
    assert history[0] == {"step": 0} and set(history[1]) == {"chunk", "total", "seconds"}


def test_a_stage_checkpoint_resumes_where_it_stopped(tmp_path):
    checkpoint = ChunkCheckpoint(tmp_path / "s.ckpt", tmp_path / "s.jsonl", 4, identity={"run": 1})
    assert checkpoint.resume(np.float64(0), "stub") == (0, 0, [])

    def stops_at_2(state, chunk):
        if chunk == 2:
            raise KeyboardInterrupt
        return stub_step(state, chunk)

    with pytest.raises(KeyboardInterrupt):
        run_chunks(stops_at_2, np.float64(0), range(0, 4), label="stub", on_chunk=checkpoint.save)
    state, done, history = checkpoint.resume(np.float64(0), "stub")
    assert (float(state), done, [row["total"] for row in history]) == (3.0, 2, [1, 3])
    logged = [json.loads(line) for line in (tmp_path / "s.jsonl").read_text().splitlines()]
    assert logged == history
    state, history = run_chunks(
        stub_step, state, range(done, 4), label="stub", history=history, on_chunk=checkpoint.save
    )
    uninterrupted, _ = run_chunks(stub_step, np.float64(0), range(0, 4), label="stub")
    assert float(state) == float(uninterrupted) == 10.0
    assert checkpoint.resume(np.float64(0), "stub")[1:] == (4, history)


def test_more_than_half_the_updates_skipped_is_a_numerical_fault():
    check_skipped("stub", {"update_skipped": np.array([True, False])}, 0)
    with pytest.raises(NumericalFaultError, match="stub: 2 of 3 updates in chunk 5"):
        check_skipped("stub", {"update_skipped": np.array([True, True, False])}, 5)


# --- the config record


def test_the_config_record_reads_back_as_written(tmp_path):
    record = config_record(QUICK)
    assert "out" not in record and "eval_share" not in record and next(iter(record["env"])) == "name"
    atomic_write_json(tmp_path / "config.json", record)
    assert read_config_record(tmp_path / "config.json", QUICK) == json.loads(json.dumps(record))
    fields = training_fields(record)
    assert "cnp.n_steps" in fields and not any(k.startswith("eval") for k in fields)
    assert "diagnostics_every" not in fields
    assert not set(ENGINE_FIELDS) & set(run_identity(QUICK))


def test_a_field_a_saved_record_lacks_counts_at_its_default():
    wanted = training_fields(config_record(QUICK))
    saved = {k: v for k, v in wanted.items() if k != "norml.sampler"}
    filled = recorded_with_defaults(QUICK, saved, wanted)
    assert filled["norml.sampler"] == type(QUICK.norml)().sampler
    changed = dataclasses.replace(QUICK, seed=7)
    assert training_differences(wanted, training_fields(config_record(changed))) == ["seed"]


# --- the evaluation store


def part(task_ids, value: float) -> dict:
    """A stub batch: returns ``[seeds=1, tasks, eval_seeds=2]``."""
    returns = np.full((1, len(task_ids), 2), value, np.float32) + np.asarray(task_ids)[None, :, None]
    return {"returns": {"mw": returns}}


def template(n: int):
    return lambda: {"returns": {"mw": np.zeros((1, n, 2), np.float32)}}


def test_the_store_gives_back_what_was_put_under_the_same_key(tmp_path):
    store = EvaluationStore(tmp_path / "evaluation", {"run": 1})
    key = store.key("all", np.arange(0, 3), np.arange(0, 3), 3, "models-a")
    assert store.get(key, template(3)) is None
    store.put(key, part([0, 1, 2], 0.5), {"git": None, "device": "cpu", "seconds": 1.5})
    assert store.path(key).name == "all_tasks_0-2.ckpt"
    np.testing.assert_array_equal(
        store.get(key, template(3))["returns"]["mw"], part([0, 1, 2], 0.5)["returns"]["mw"]
    )
    assert (
        store.get(store.key("all", np.arange(0, 3), np.arange(0, 3), 4, "models-a"), template(3)) is None
    )  # another size
    assert (
        EvaluationStore(store.folder, {"run": 2}).get(
            EvaluationStore(store.folder, {"run": 2}).key(
                "all", np.arange(0, 3), np.arange(0, 3), 3, "models-a"
            ),
            template(3),
        )
        is None
    )
    assert store.computed("models-a") == [{"git": None, "device": "cpu", "seconds": 1.5}]
    assert (
        store.computed("models-b") == []
        and EvaluationStore(store.folder, {"run": 2}).computed("models-a") == []
    )


def test_a_damaged_batch_is_computed_again(tmp_path):
    store = EvaluationStore(tmp_path, {"run": 1})
    key = store.key("all", np.arange(2), np.arange(2), 2, "m")
    store.path(key).write_bytes(b"not a checkpoint")
    assert store.get(key, template(2)) is None and store.computed("m") == []


def test_stored_returns_join_in_task_order(tmp_path):
    record = config_record(QUICK)
    atomic_write_json(tmp_path / "config.json", record)
    store = EvaluationStore(tmp_path / "evaluation", identity_of_record(json.loads(json.dumps(record))))
    for ids in ([3, 4], [0, 1, 2]):
        store.put(store.key("all", np.asarray(ids), np.asarray(ids), 3, "m"), part(ids, 0.0), {})
    stored = stored_evaluation(tmp_path)
    assert stored["all"]["task_ids"] == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(stored["all"]["returns"]["mw"][0, :, 0], [0, 1, 2, 3, 4])


# --- the share stop, a status


def stub_evaluator(meta_params, cnp_model, keys, n_context, task_ids, first_task):
    """A batch evaluator of no model: returns ``[seeds=1, tasks, eval_seeds=2]`` from the ids."""
    returns = task_ids.astype(jnp.float32)[None, :, None] * 10 + n_context + jnp.zeros((1, 1, 2))
    return {"returns": {"mw": returns}}


def evaluate_stub(store, share):
    env = SimpleNamespace(target_task_ids=tuple(range(10, 15)), horizon=7)  # ids unlike their indices
    settings = (Setting("whole"), Setting("two", 2))
    models = ({"w": np.ones(2, np.float32)}, {"c": np.zeros(1, np.float32)}, None)
    return evaluation._evaluate_in_batches(env, stub_evaluator, 2, models, settings, None, store, share)


def test_an_evaluation_share_stops_with_a_status_and_the_shares_finish_together(tmp_path):
    whole = evaluate_stub(None, (0, 1))
    assert whole.status is RunStatus.FINISHED and whole.message == ""
    np.testing.assert_array_equal(
        whole.evaluations["two"]["returns"]["mw"][0, :, 0], [102, 112, 122, 132, 142]
    )
    store = EvaluationStore(tmp_path, {"run": 1})
    first = evaluate_stub(store, (0, 2))
    assert first.status is RunStatus.SHARE_STORED and first.evaluations == {}
    assert first.message.startswith(
        f"share 0 of 2 of the evaluation is stored in {tmp_path}; 3 of the 6 batches"
    )
    # the plan: (whole, two) x tasks (0-1, 2-3, 4-4), by index; share 0 took every other one
    assert sorted(p.name for p in tmp_path.glob("*.ckpt")) == [
        "two_tasks_2-3.ckpt",
        "whole_tasks_0-1.ckpt",
        "whole_tasks_4-4.ckpt",
    ]
    second = evaluate_stub(store, (1, 2))  # loads the first share's batches, computes its own
    assert second.status is RunStatus.FINISHED
    for setting in ("whole", "two"):
        np.testing.assert_array_equal(
            second.evaluations[setting]["returns"]["mw"], whole.evaluations[setting]["returns"]["mw"]
        )


def test_a_share_needs_a_store():
    with pytest.raises(errors.ConfigError, match="needs a store"):
        evaluation.evaluate(*[None] * 8, share=(0, 2))


def test_the_command_line_ends_a_stored_share_with_a_stopped_line(capsys, monkeypatch, tmp_path):
    import experiments.cli as cli

    message = "share 0 of 2 of the evaluation is stored in somewhere"
    monkeypatch.setattr(
        cli, "run_experiment", lambda cfg, command: RunResult(RunStatus.SHARE_STORED, None, message)
    )
    assert point.main(["--preset", "quick", "--out", str(tmp_path / "run")]) is None  # exit 0
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"stopped: {message}"


# --- errors


def test_every_exception_class_of_the_package_derives_from_the_base():
    classes = []
    for info in pkgutil.walk_packages(mwcnp_jax.__path__, "mwcnp_jax."):
        try:
            module = importlib.import_module(info.name)
        except ImportError:  # an optional engine missing here
            continue
        classes += [
            cls
            for _, cls in inspect.getmembers(module, inspect.isclass)
            if issubclass(cls, BaseException) and cls.__module__ == info.name
        ]
    assert len(classes) >= 10
    assert [cls for cls in classes if not issubclass(cls, errors.MwcnpError)] == []


def test_a_checkpoint_of_more_chunks_than_the_config_is_refused(tmp_path):
    save_checkpoint(tmp_path / "s.ckpt", np.float64(0), {"chunks_done": 5, "history": []})
    with pytest.raises(errors.MwcnpError, match="exceeds this config's 4 chunks"):
        ChunkCheckpoint(tmp_path / "s.ckpt", tmp_path / "s.jsonl", 4).resume(np.float64(0), "stub")
