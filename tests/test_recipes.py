"""The recipes of docs/recipes.md, each run as written (tiny sizes; a finished run's path swapped
for one the test makes)."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest
from subprocess_env import ROOT, subprocess_env
from test_readme_example import example_block, run_example


@pytest.mark.slow
def test_add_environment(capsys):
    run_example("add_environment")
    assert capsys.readouterr().out.strip() == "(3,) (3, 4, 10, 10, 1)"


@pytest.mark.slow
def test_own_dataset(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the recipe writes runs/my_dataset
    run_example("own_dataset")
    printed = capsys.readouterr().out
    first, last, nll = map(float, re.search(r"loss (\S+) -> (\S+), held-out NLL (\S+)", printed).groups())
    assert last < first  # 300 steps of Adam learn the line's dynamics
    predicted, true = map(float, re.search(r"predicted (\S+) \+- \S+, true (\S+)", printed).groups())
    assert abs(predicted - true) < 0.1


@pytest.mark.slow  # a process of its own on 4 simulated devices
def test_seeds_and_devices():
    code, page = example_block("seeds_and_devices")
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=subprocess_env(devices=4)
    )
    assert result.returncode == 0, f"{page}: {result.stderr[-3000:]}"
    assert result.stdout.strip() == "4 (2,)"


def test_evaluate_run(point_run, capsys):
    run_example("evaluate_run", {'"runs/point"': repr(str(point_run))})
    rows = dict(line.split() for line in capsys.readouterr().out.strip().splitlines())
    assert {"PRE", "NORML-1", "MWCNP", "ORACLE"} <= set(rows)
    assert all(float(loss) >= 0 for loss in rows.values())  # the point's loss: minus a return <= 0


def test_add_method(monkeypatch, capsys):
    from mwcnp_jax import methods

    monkeypatch.setattr(methods, "METHODS", methods.METHODS)  # the registry as it was, after the test
    run_example("add_method")
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[0] == "['DATA', 'IMAGINED', 'MWCNP', 'NORML-1', 'OFFSET', 'ORACLE', 'PRE'] (10, 1)"
    assert "('IMAGINED', 'MWCNP')" in printed[1]
