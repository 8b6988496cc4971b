"""Every tool's boundary and the library's typed errors: one line, a non-zero exit, nothing written.

The subprocess cases are those where the boundary itself (a backend that does not start, 64-bit
mode set in the environment) is what is tested; the others call the tools in this process.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from flax import serialization
from subprocess_env import subprocess_env

from experiments import point, render, report
from experiments.cli import boundary
from mwcnp_jax import errors, load_run
from mwcnp_jax.checkpoint import read_checkpoint_meta, save_checkpoint
from mwcnp_jax.data import DatasetError
from mwcnp_jax.envs import UnknownEnvironmentError
from mwcnp_jax.io import FileFormatError
from mwcnp_jax.memory import MemoryBudgetError
from mwcnp_jax.pipeline import (
    NumericalFaultError,
    PhysicsDivergedError,
    config_record,
    preflight,
    run_identity,
)
from mwcnp_jax.run_folder import LOCK, RunFolderError, mark_run_folder
from mwcnp_jax.sharding import DeviceError

ROOT = Path(__file__).parents[1]
QUICK = point.PRESETS["quick"]


def one_error_line(capsys, main, argv) -> tuple[int, list[str]]:
    """``main(argv)`` in this process -> (exit status, stderr lines)."""
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    return exit_.value.code, capsys.readouterr().err.strip().splitlines()


def test_every_library_error_derives_from_one_base():
    classes = [
        DeviceError,
        UnknownEnvironmentError,
        RunFolderError,
        DatasetError,
        FileFormatError,
        MemoryBudgetError,
        NumericalFaultError,
        PhysicsDivergedError,
        errors.ConfigError,
        errors.PrecisionError,
    ]
    assert all(issubclass(cls, errors.MwcnpError) for cls in classes)
    # and they are still what they were, for code that catches the built-in class
    assert issubclass(FileFormatError, ValueError) and issubclass(DeviceError, RuntimeError)


def test_a_config_value_no_run_can_use_is_a_config_error():
    with pytest.raises(errors.ConfigError, match="cnp.steps_per_chunk must be positive"):
        type(QUICK.cnp)(steps_per_chunk=0)


def test_the_boundary_names_a_backend_that_did_not_start(capsys, monkeypatch):
    """jax 0.10 reports a platform whose plugin is missing as a bare AssertionError; the boundary
    turns it into the backend's one-line failure, and re-raises it where the backend is fine."""
    import experiments.cli as cli

    def fails():
        with boundary():
            raise AssertionError

    monkeypatch.setattr(
        cli, "backend_failure", lambda: DeviceError("no usable JAX device (JAX_PLATFORMS=cuda)")
    )
    code, err = one_error_line(capsys, lambda argv: fails(), [])
    assert code == 1 and err == ["error: no usable JAX device (JAX_PLATFORMS=cuda)"]
    monkeypatch.setattr(cli, "backend_failure", lambda: None)
    with pytest.raises(AssertionError):
        fails()


# (module and arguments): every tool, each reaching the boundary before any file is read
TOOLS = [
    ["experiments.point", "--preset", "quick"],
    *(  # each a process of its own: the same check, in the slow step
        pytest.param(tool, marks=pytest.mark.slow)
        for tool in (
            ["experiments", "cartpole", "--preset", "quick"],
            ["experiments.report", "RUN"],
            ["experiments.compare", "RUN", "RUN"],
            ["experiments.render", "RUN"],
            ["experiments.walker_imagination", "RUN"],
            ["benchmarks.device_invariance"],
        )
    ),
]


@pytest.mark.parametrize(
    "tool", TOOLS, ids=lambda t: t[0] if len(t) < 2 or t[1] != "cartpole" else "cartpole"
)
def test_64_bit_mode_is_refused_by_every_tool_in_one_line(tmp_path, tool):
    out = tmp_path / "run"
    argv = [str(out) if arg == "RUN" else arg for arg in tool]
    if tool[0].startswith("experiments") and "RUN" not in tool:
        argv += ["--out", str(out)]
    result = subprocess.run(
        [sys.executable, "-m", *argv],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=subprocess_env(JAX_ENABLE_X64="1"),
        timeout=300,
    )
    err = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(err) == 1, result.stderr[-2000:]
    assert err[0].startswith("error: JAX_ENABLE_X64") and "float32" in err[0], err
    assert not out.exists()


def test_load_run_on_a_folder_that_holds_no_run_says_so(tmp_path):
    with pytest.raises(RunFolderError, match="is not a run folder .it holds no config.json"):
        load_run(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"plots": [1, 2]}))
    with pytest.raises(RunFolderError, match="is not a run folder .* no env section"):
        load_run(tmp_path)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda r: r.update(meta_chunk_iterations=0), "meta_chunk_iterations must be positive"),
        (lambda r: r["cnp"].update(steps_per_chunk=0), "cnp.steps_per_chunk must be positive"),
        (lambda r: r["norml"].update(n_iterations=150), "not a multiple of meta_chunk_iterations"),
        (lambda r: r.pop("norml"), "no field 'norml'"),
    ],
)
def test_load_run_refuses_a_config_no_run_can_use_naming_the_field(tmp_path, edit, message):
    record = config_record(QUICK)
    edit(record)
    (tmp_path / "config.json").write_text(json.dumps(record))
    with pytest.raises(FileFormatError, match=message) as err:
        load_run(tmp_path)
    assert str(tmp_path / "config.json") in str(err.value) and "\n" not in str(err.value)


def test_render_on_a_point_run_is_refused_in_one_line(capsys, tmp_path):
    out = mark_run_folder(tmp_path)
    (out / "config.json").write_text(json.dumps(config_record(QUICK)))
    code, err = one_error_line(capsys, render.main, [str(out)])
    assert code == 1 and err == [f"error: {out} is a point run; render draws Walker runs only"]


def _results_record(n_tasks: int, with_per_task: bool = True) -> dict:
    rows = [
        {
            "setting": "1-rollout",
            "method": m,
            "mean": 1.0,
            **({"per_task": [1.0] * n_tasks} if with_per_task else {}),
        }
        for m in ("MWCNP", "NORML-1")
    ]
    ids = list(QUICK.env.target_task_ids)[:n_tasks]
    return {"env": "point", "metric": "post_update_loss", "target_task_ids": ids, "rows": rows}


@pytest.mark.parametrize(
    "record, message",
    [
        (_results_record(10, with_per_task=False), "$.rows[0]: 'per_task' is a required property"),
        (_results_record(9), "its 9 target tasks are not the 10 of its run's config.json"),
        (
            {**_results_record(10), "rows": [{**_results_record(10)["rows"][0], "per_task": [1.0]}]},
            "holds 1 per-task",
        ),
    ],
    ids=["no per_task", "fewer target tasks", "short per_task"],
)
def test_report_refuses_results_that_do_not_fit_their_config(capsys, tmp_path, record, message):
    run = mark_run_folder(tmp_path)
    (run / "config.json").write_text(json.dumps(config_record(QUICK)))
    (run / "results.json").write_text(json.dumps(record))
    code, err = one_error_line(capsys, report.main, [str(run)])
    assert code == 1 and len(err) == 1 and message in err[0] and str(run / "results.json") in err[0], err
    assert not (run / "figures").exists()


def _checkpoint_of(path: Path, cfg, chunks_done: int = 1) -> None:
    meta = {"chunks_done": chunks_done, "history": [], "run": run_identity(cfg)}
    save_checkpoint(path, {"w": np.zeros(2, np.float32)}, meta)


def test_checkpoint_metadata_is_covered_by_its_checksum(tmp_path):
    path = tmp_path / "meta.ckpt"
    _checkpoint_of(path, QUICK)
    record = serialization.msgpack_restore(path.read_bytes())
    record["meta"] = record["meta"].replace('"chunks_done": 1', '"chunks_done": 2')
    path.write_bytes(serialization.msgpack_serialize(record))
    with pytest.raises(FileFormatError, match="checksum mismatch"):
        read_checkpoint_meta(path)


OTHER_SEED = QUICK.__class__(**{**QUICK.__dict__, "seed": 7})


def _stored_piece(out: Path, piece: str) -> None:
    """A piece of a run of seed 7 in the run folder ``out``."""
    if piece == "checkpoint":
        _checkpoint_of(out / "checkpoints" / "meta.ckpt", OTHER_SEED)
    elif piece == "dataset":
        from mwcnp_jax.data import DatasetWriter
        from mwcnp_jax.pipeline import dataset_expectations

        expected = dataset_expectations(QUICK.env, QUICK.norml)
        DatasetWriter(
            out / "dataset",
            env_name=expected.pop("env"),
            **expected,
            seed=7,
            extra_meta={"run": run_identity(OTHER_SEED)},
        )
    else:
        identity = {**config_record(OTHER_SEED)}
        for field in ("diagnostics_every", "max_diverged_fraction"):
            identity.pop(field)
        save_checkpoint(
            out / "evaluation" / "1-rollout_tasks_0-9.ckpt", {"r": np.zeros(1)}, {"identity": identity}
        )


@pytest.mark.parametrize("with_config", [True, False], ids=["resumed", "overwrite cut short"])
@pytest.mark.parametrize(
    "piece, where",
    [("checkpoint", "checkpoints/meta.ckpt"), ("dataset", "dataset"), ("evaluation", "evaluation/")],
)
def test_a_stored_piece_of_another_seed_is_refused_on_resume(capsys, tmp_path, piece, where, with_config):
    out = mark_run_folder(tmp_path)
    if with_config:
        (out / "config.json").write_text(json.dumps(config_record(QUICK)))
    _stored_piece(out, piece)
    (out / LOCK).write_text("123\n")  # the lock file of the run that stored it
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(RunFolderError, match=f"{where}.* was made under another config or seed .seed differ"):
        preflight(out, QUICK, QUICK.seed_list)
    code, err = one_error_line(capsys, point.main, ["--preset", "quick", "--out", str(out)])
    assert code == 1 and len(err) == 1 and "was made under another config or seed (seed differ)" in err[0], (
        err
    )
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
