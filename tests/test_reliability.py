"""Bad input ends in one line on stderr and a non-zero exit, and damages nothing on disk."""

import errno
import json
import os

import numpy as np
import pytest

import experiments.__main__ as experiments_main
from experiments import point
from mwcnp_jax import io as mw_io
from mwcnp_jax.data import DatasetError, DatasetWriter, load_dataset
from mwcnp_jax.pipeline import RunFolderError, config_record
from mwcnp_jax.run_folder import mark_run_folder

QUICK = ["--preset", "quick"]


def run_cli(capsys, main, argv):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return exit_.value.code, err


CASES = [
    (experiments_main.main, ["pendulum"], "unknown environment 'pendulum'"),
    (experiments_main.main, ["--seed", "1"], "name an environment first"),
    (point.main, ["--preset", "huge"], "unknown preset 'huge'"),
    (point.main, [*QUICK, "--bogus", "1"], "Unrecognized options: --bogus"),
    (point.main, [*QUICK, "--seed", "abc"], "Error parsing --seed"),
    (point.main, [*QUICK, "--norml.tasks-per-iteration", "0"], "tasks_per_iteration must be positive"),
    (point.main, [*QUICK, "--norml.rollouts-per-task", "-4"], "rollouts_per_task must be positive"),
    (point.main, [*QUICK, "--cnp.n-steps", "-5"], "cnp.n_steps must be positive"),
    (point.main, [*QUICK, "--env.horizon", "-3"], "env.horizon must be positive"),
    (point.main, [*QUICK, "--eval.n-seeds", "0"], "eval.n_seeds must be positive"),
    (point.main, [*QUICK, "--norml.variant", "ppo"], "invalid choice 'ppo' for argument '--norml.variant'"),
    (
        point.main,
        [*QUICK, "--norml.policy-activation", "gelu"],
        "Expected one of ('tanh', 'relu', 'identity')",
    ),
    (point.main, [*QUICK, "--cnp.min-context", "9", "--cnp.max-context", "3"], "min_context=9 exceeds"),
    (point.main, [*QUICK, "--norml.log-rollouts-per-phase", "50"], "log_rollouts_per_phase must be in"),
    (point.main, [*QUICK, "--meta-chunk-iterations", "0"], "meta_chunk_iterations must be positive"),
    (point.main, [*QUICK, "--prng-impl", "mt19937"], "invalid choice 'mt19937' for argument '--prng-impl'"),
    (point.main, [*QUICK, "--cnp.compute-dtype", "float16"], "Expected one of ('float32', 'bfloat16')"),
    (point.main, [*QUICK, "--cnp.max-context", "1000"], "cnp.max_context=1000 exceeds the 100 transitions"),
    (point.main, [*QUICK, "--norml.n-iterations", "150"], "not a multiple of meta_chunk_iterations"),
    (point.main, [*QUICK, "--cnp.n-steps", "700"], "not a multiple of cnp.steps_per_chunk"),
    (
        point.main,
        [*QUICK, "--eval.imagination-noise", "-1"],
        "imagination_noise must be non-negative and finite",
    ),
    (point.main, [*QUICK, "--eval-share", "2", "2"], "eval_share=2 2: needs 0 <= K < N"),
]


@pytest.mark.parametrize("main, argv, message", CASES, ids=[" ".join(c[1][-2:]) for c in CASES])
def test_bad_command_line(capsys, tmp_path, main, argv, message):
    code, err = run_cli(capsys, main, [*argv, "--out", str(tmp_path / "run")])
    assert code != 0
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err
    assert not (tmp_path / "run").exists()


def test_output_path_that_is_a_file(capsys, tmp_path):
    target = tmp_path / "results.txt"
    target.write_text("keep me")
    code, err = run_cli(capsys, point.main, [*QUICK, "--out", str(target)])
    assert code == 1 and "exists and is not a folder" in err[-1]
    assert target.read_text() == "keep me"


@pytest.mark.parametrize("where", ["under_a_file", "proc"])
def test_unwritable_output_folder(capsys, tmp_path, where):
    out = tmp_path / "a_file" / "run" if where == "under_a_file" else "/proc/mwcnp_run"
    (tmp_path / "a_file").write_text("x")
    code, err = run_cli(capsys, point.main, [*QUICK, "--out", str(out)])
    assert code == 1 and len(err) == 1 and "not writable" in err[0], err


def _quick_config(out):
    return point.PRESETS["quick"].__class__(**{**point.PRESETS["quick"].__dict__, "out": out})


def test_finished_run_is_kept(capsys, tmp_path):
    out = mark_run_folder(tmp_path)
    (out / "results.json").write_text('{"rows": []}')
    code, err = run_cli(capsys, point.main, [*QUICK, "--out", str(out)])
    assert code == 1 and "already holds a finished run" in err[-1]
    assert (out / "results.json").read_text() == '{"rows": []}'


def test_partial_run_with_other_config_is_refused(capsys, tmp_path):
    out = mark_run_folder(tmp_path)
    other = config_record(_quick_config(out))
    other["seed"] = 99
    (out / "config.json").write_text(json.dumps(other))
    code, err = run_cli(capsys, point.main, [*QUICK, "--out", str(out)])
    assert code == 1 and "partial run with another config (seed differ)" in err[-1]
    assert json.loads((out / "config.json").read_text())["seed"] == 99


def test_partial_run_resumes_with_other_evaluation_settings(tmp_path):
    """eval.* may change on resume (a smaller batch where the evaluation ran out of memory);
    config.json then records the new settings (batches stored under the old ones no longer match
    and are computed again: test_adapt)."""
    from mwcnp_jax.pipeline import prepare_run_folder

    out = mark_run_folder(tmp_path)
    cfg = _quick_config(out)
    saved = config_record(cfg)
    saved["eval"]["tasks_per_batch"] = cfg.eval.tasks_per_batch + 7
    (out / "config.json").write_text(json.dumps(saved))
    lock, resuming = prepare_run_folder(out, cfg, overwrite=False)
    lock.release()
    assert resuming and json.loads((out / "config.json").read_text()) == config_record(cfg)


def test_partial_run_recorded_before_a_setting_existed_resumes(tmp_path):
    """A config.json without a field added since (an outer-update setting) ran with its default:
    the run resumes; a recorded value other than the default is still refused."""
    from mwcnp_jax.pipeline import prepare_run_folder

    out = mark_run_folder(tmp_path)
    cfg = _quick_config(out)
    saved = config_record(cfg)
    for name in ("outer_epochs", "lr_schedule", "clip_ratio", "log_std_floor"):
        del saved["norml"][name]
    (out / "config.json").write_text(json.dumps(saved))
    lock, resuming = prepare_run_folder(out, cfg, overwrite=False)
    lock.release()
    assert resuming
    saved["norml"]["outer_epochs"] = 3
    (out / "config.json").write_text(json.dumps(saved))
    with pytest.raises(RunFolderError, match="norml.outer_epochs"):
        prepare_run_folder(out, cfg, overwrite=False)


def test_corrupted_checkpoint_on_resume_is_named(capsys, tmp_path):
    out = mark_run_folder(tmp_path)
    (out / "checkpoints").mkdir()
    (out / "config.json").write_text(json.dumps(config_record(_quick_config(out))))
    (out / "checkpoints" / "meta.ckpt").write_bytes(b"\x93garbage")
    code, err = run_cli(capsys, point.main, [*QUICK, "--out", str(out)])
    assert code == 1 and "meta.ckpt" in err[-1] and "corrupted" in err[-1]
    assert (out / "checkpoints" / "meta.ckpt").read_bytes() == b"\x93garbage"


def test_dataset_of_another_environment_in_the_run_folder(capsys, tmp_path):
    out = mark_run_folder(tmp_path)
    (out / "config.json").write_text(json.dumps(config_record(_quick_config(out))))
    DatasetWriter(
        out / "dataset", env_name="cartpole", obs_dim=4, act_dim=1, horizon=500, rollouts_per_batch=2, seed=0
    )
    code, err = run_cli(capsys, point.main, [*QUICK, "--out", str(out)])
    assert code == 1 and "env='cartpole'" in err[-1]


def test_nan_inside_a_stored_shard_is_refused(tmp_path):
    writer = DatasetWriter(
        tmp_path / "ds", env_name="point", obs_dim=2, act_dim=2, horizon=3, rollouts_per_batch=1, seed=0
    )
    shard = dict(
        obs=np.zeros((1, 1, 3, 2), np.float32),
        action=np.zeros((1, 1, 3, 2), np.float32),
        next_obs=np.zeros((1, 1, 3, 2), np.float32),
        mask=np.ones((1, 1, 3), bool),
        done=np.zeros((1, 1, 3), bool),
        task_id=np.zeros(1, np.int32),
        iteration=np.zeros(1, np.int32),
        task_descriptor=np.zeros(1, np.float32),
    )
    writer.append(**shard)
    shard["obs"][0, 0, 1, 1] = np.inf
    path = tmp_path / "ds" / "shard_00000.npz"
    np.savez(path, **shard)  # a file rewritten behind the writer's back, checksum made to match
    meta = json.loads((tmp_path / "ds" / "meta.json").read_text())
    meta["shards"][0]["sha256"] = mw_io.sha256_file(path)
    (tmp_path / "ds" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="obs holds NaN or Inf"):
        load_dataset(tmp_path / "ds")


def test_full_disk_leaves_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "results.json"
    mw_io.atomic_write_json(path, {"old": True})

    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(OSError, match="No space left"):
        mw_io.atomic_write_json(path, {"new": True})
    assert json.loads(path.read_text()) == {"old": True}
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # no temporary left behind
