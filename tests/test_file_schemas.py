"""Files that parse but have the wrong shape are refused when read, in one line naming the file
and the key, before any work: results (``experiments.compare``), dataset metadata, checkpoint
metadata, run configs (resumed and reused)."""

import dataclasses
import json

import numpy as np
import pytest

from experiments import compare, point
from mwcnp_jax.checkpoint import save_checkpoint
from mwcnp_jax.data import DatasetError, DatasetWriter, load_dataset
from mwcnp_jax.pipeline import config_record
from mwcnp_jax.run_folder import mark_run_folder
from mwcnp_jax.runs import check_record_fields, config_sections

QUICK = [
    "--preset",
    "quick",
    "--norml.n-iterations",
    "100",
    "--cnp.n-steps",
    "300",
    "--cnp.steps-per-chunk",
    "300",
]


def one_error_line(capsys, main, argv) -> str:
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 1 and len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def results_record() -> dict:
    return {
        "metric": "post_update_return",
        "target_task_ids": [0, 1],
        "rows": [{"setting": "1-rollout", "method": "MWCNP", "per_task": [1.0, 2.0]}],
    }


def _set(record: dict, path: str, value) -> dict:
    *keys, last = path.split(".")
    node = record
    for key in keys:
        node = node[int(key)] if key.isdigit() else node[key]
    if value is KeyError:
        del node[last]
    else:
        node[last] = value
    return record


RESULTS_CASES = [
    ("rows", KeyError, "$: 'rows' is a required property"),
    ("metric", 3, "$.metric: 3 is not of type 'string'"),
    ("target_task_ids", "0,1", "$.target_task_ids: '0,1' is not of type 'array'"),
    ("rows.0.per_task", "1.0 2.0", "$.rows[0].per_task: '1.0 2.0' is not of type 'array'"),
    ("rows.0.per_task", [1.0, "2"], "$.rows[0].per_task[1]: '2' is not of type 'number'"),
    ("rows.0.method", KeyError, "$.rows[0]: 'method' is a required property"),
    ("rows.0.per_task", [1.0], "$.rows[0].per_task has 1 values for 2 target tasks"),
    ("rows.0.per_task", [1.0, float("nan")], "$.rows[0].per_task[1]: nan is not of type 'number'"),
]


@pytest.mark.parametrize(
    "key, value, message", RESULTS_CASES, ids=[f"{c[0]}={c[1]!r}" for c in RESULTS_CASES]
)
def test_compare_refuses_a_results_file_of_the_wrong_shape(capsys, tmp_path, key, value, message):
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        record = results_record() if name == "a" else _set(results_record(), key, value)
        (tmp_path / name / "results.json").write_text(json.dumps(record))
    line = one_error_line(capsys, compare.main, [str(tmp_path / "a"), str(tmp_path / "b")])
    assert str(tmp_path / "b" / "results.json") in line and message in line, line


def test_compare_refuses_a_results_file_that_is_not_an_object(capsys, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "results.json").write_text("[1, 2]")
    line = one_error_line(capsys, compare.main, [str(tmp_path / "a"), str(tmp_path / "a")])
    assert "results.json: $: [1, 2] is not of type 'object'" in line


def _dataset(root):
    writer = DatasetWriter(
        root, env_name="point", obs_dim=2, act_dim=2, horizon=3, rollouts_per_batch=1, seed=0
    )
    writer.append(
        obs=np.zeros((1, 1, 3, 2)),
        action=np.zeros((1, 1, 3, 2)),
        next_obs=np.zeros((1, 1, 3, 2)),
        mask=np.ones((1, 1, 3), bool),
        done=np.zeros((1, 1, 3), bool),
        task_id=np.zeros(1, np.int32),
        iteration=np.zeros(1, np.int32),
        task_descriptor=np.zeros(1, np.float32),
    )
    return json.loads((root / "meta.json").read_text())


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("shards.0.sha256", KeyError, "$.shards[0]: 'sha256' is a required property"),
        ("shards.0.file", "../../etc/passwd", "$.shards[0].file: '../../etc/passwd' does not match"),
        ("horizon", "3", "$.horizon: '3' is not of type 'integer'"),
        ("rollouts_per_batch", -1, "$.rollouts_per_batch: -1 is less than the minimum of 0"),
        ("shards", {}, "$.shards: {} is not of type 'array'"),
    ],
)
@pytest.mark.parametrize("reader", ["load", "resume_writer"])
def test_dataset_metadata_of_the_wrong_shape_is_refused(tmp_path, key, value, message, reader):
    meta = _set(_dataset(tmp_path / "ds"), key, value)
    (tmp_path / "ds" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError) as err:
        if reader == "load":
            load_dataset(tmp_path / "ds")
        else:
            DatasetWriter(
                tmp_path / "ds",
                env_name="point",
                obs_dim=2,
                act_dim=2,
                horizon=3,
                rollouts_per_batch=1,
                seed=0,
            ).truncate(0)
    assert str(tmp_path / "ds" / "meta.json") in str(err.value) and message in str(err.value)


def _resumable_folder(tmp_path):
    """A run folder holding the config of ``QUICK``, as a run killed early leaves it."""
    out = mark_run_folder(tmp_path)
    quick = point.PRESETS["quick"]
    cfg = dataclasses.replace(
        quick,
        out=out,
        norml=dataclasses.replace(quick.norml, n_iterations=100),
        cnp=dataclasses.replace(quick.cnp, n_steps=300, steps_per_chunk=300),
    )
    (out / "config.json").write_text(json.dumps(config_record(cfg)))
    (out / "checkpoints").mkdir()
    return out


@pytest.mark.parametrize(
    "checkpoint, meta, message",
    [
        ("meta.ckpt", {"history": []}, "$: 'chunks_done' is a required property"),
        ("cnp.ckpt", {"chunks_done": "1", "history": []}, "$.chunks_done: '1' is not of type 'integer'"),
        ("cnp.ckpt", {"chunks_done": 1, "history": {}}, "$.history: {} is not of type 'array'"),
        ("meta.ckpt", {"chunks_done": 7, "history": []}, "$.chunks_done=7 exceeds this config's 1 chunks"),
    ],
)
def test_checkpoint_metadata_of_the_wrong_shape_is_refused_before_any_work(
    capsys, tmp_path, checkpoint, meta, message
):
    out = _resumable_folder(tmp_path)
    save_checkpoint(out / "checkpoints" / checkpoint, {"w": np.zeros(2)}, meta)
    line = one_error_line(capsys, point.main, [*QUICK, "--out", str(out)])
    assert f"checkpoints/{checkpoint} metadata: {message}" in line, line
    assert not (out / "dataset").exists()  # refused before meta-training started


def test_a_reused_run_config_with_a_field_this_version_lacks_is_refused(capsys, tmp_path):
    """A key that is neither a field nor a fact of its section (a field renamed since the run
    was written) is named, not replaced by the field's default; a fact such as ``obs_dim``,
    which earlier versions wrote into the env section, is left out."""
    src = _resumable_folder(tmp_path / "src")
    record = json.loads((src / "config.json").read_text())
    assert config_sections({**record, "env": {**record["env"], "obs_dim": 2}})["env"].obs_dim == 2
    # The fields are checked without building the saved config: a run trained with an engine
    # this machine lacks (Walker on Warp, evaluated on native MuJoCo) is still reusable. A saved
    # env that cannot be built here gets as far as the comparison of training configs.
    unbuildable = {**record, "env": {**record["env"], "horizon": -1}}
    check_record_fields(unbuildable)
    with pytest.raises(ValueError, match="horizon"):
        config_sections(unbuildable)
    (src / "config.json").write_text(json.dumps(unbuildable))
    reuse = [*QUICK, "--out", str(tmp_path / "run"), "--reuse-training-from", str(src)]
    line = one_error_line(capsys, point.main, reuse)
    assert "was trained with another config (env.horizon differ)" in line, line
    record["env"]["rotation_range"] = [0.0, 1.0]
    (src / "config.json").write_text(json.dumps(record))
    line = one_error_line(capsys, point.main, reuse)
    assert "PointEnv has no field 'rotation_range'" in line, line
    assert not (tmp_path / "run").exists()


def test_a_resumed_run_config_of_the_wrong_shape_names_the_key(capsys, tmp_path):
    out = _resumable_folder(tmp_path)
    record = json.loads((out / "config.json").read_text())
    record["norml"] = "point_norml"
    (out / "config.json").write_text(json.dumps(record))
    line = one_error_line(capsys, point.main, [*QUICK, "--out", str(out)])
    assert "config.json: $.norml: 'point_norml' is not of type 'object'" in line, line


@pytest.mark.parametrize(
    "config, message",
    [
        ([], "$: [] is not of type 'object'"),
        ({"env": {}, "norml": {}, "cnp": {}}, "$: 'eval' is a required property"),
        (
            {"seed": "0", "env": {}, "norml": {}, "cnp": {}, "eval": {}},
            "$.seed: '0' is not of type 'integer'",
        ),
    ],
)
def test_a_reused_run_config_of_the_wrong_shape_names_the_key(capsys, tmp_path, config, message):
    src = tmp_path / "src"
    src.mkdir()
    (src / "config.json").write_text(json.dumps(config))
    line = one_error_line(
        capsys, point.main, [*QUICK, "--out", str(tmp_path / "run"), "--reuse-training-from", str(src)]
    )
    assert f"{src / 'config.json'}: {message}" in line, line
    assert not (tmp_path / "run").exists()
