"""``benchmarks.suite_compiles``: a pytest run on an empty compilation cache, its tests' JAX
compile time summed from ``jax.monitoring`` events."""

import json

import pytest

from benchmarks import suite_compiles


@pytest.mark.slow
def test_each_test_gets_its_wall_and_compile_time(tmp_path):
    record = suite_compiles.run(True, tmp_path, ["tests/test_point_env.py"])
    assert record["pytest_exit"] == 0 and "3 passed" in record["pytest_summary"]
    tests = record["tests"]
    assert sorted(name.split("::")[1] for name in tests) == [
        "test_step_matches_equations",
        "test_task_grid_and_targets",
        "test_unknown_environment_is_named",
    ]
    stepped = tests["tests/test_point_env.py::test_step_matches_equations"]
    assert stepped["compiles"] >= 1 and 0 < suite_compiles.compile_seconds(stepped) <= stepped["wall_s"]
    assert tests["tests/test_point_env.py::test_unknown_environment_is_named"]["compiles"] == 0
    files = suite_compiles.by_file(tests)
    assert list(files) == ["tests/test_point_env.py"]
    assert files["tests/test_point_env.py"]["compiles"] == sum(t["compiles"] for t in tests.values())
    written = json.loads((tmp_path / "suite_compiles_quick_cpu.json").read_text())
    assert written["tests"] == tests and written["benchmark"] == "suite_compiles"
