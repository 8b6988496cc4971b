"""Where a cold test run's time goes: each test's wall time and the JAX compile time in it.

Runs ``python -m pytest`` (the default selection, or ``tests/test_norml.py`` with ``--quick``)
in a subprocess on an empty persistent compilation cache, as CI does, with this module loaded as
a pytest plugin: it listens to JAX's compile-time events (``jax.monitoring``: tracing, lowering
to StableHLO, XLA compiles) and sums them per test. Compiles in the experiment subprocesses some
tests start are not seen; their tests count as wall time only. Prints the files and the tests
that take longest and writes the per-test record.

    python -m benchmarks.suite_compiles [--quick] [--out DIR] [-- PYTEST ARGS ...]
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from benchmarks import common

RECORD_ENV = "MWCNP_SUITE_COMPILES_RECORD"  # where the plugin writes its per-test sums
COMPILE_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "compile",
}
ROOT = Path(__file__).resolve().parents[1]


# -- the pytest plugin (loaded in the pytest subprocess with ``-p benchmarks.suite_compiles``) --

_current = {"test": "collection"}
_seconds: dict[str, dict[str, float]] = collections.defaultdict(lambda: collections.defaultdict(float))
_compiles: collections.Counter[str] = collections.Counter()
_wall: dict[str, float] = {}


def _on_duration(event: str, duration_secs: float, **_: str | int) -> None:
    phase = COMPILE_EVENTS.get(event)
    if phase is not None:
        _seconds[_current["test"]][phase] += duration_secs
        _compiles[_current["test"]] += phase == "compile"


def pytest_configure(config) -> None:
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):  # the test's setup, call and teardown
    _current["test"] = item.nodeid
    start = time.perf_counter()
    yield
    _wall[item.nodeid] = time.perf_counter() - start


def pytest_sessionfinish(session) -> None:
    path = os.environ.get(RECORD_ENV)
    if path:
        tests = {
            test: {"wall_s": wall, "compiles": _compiles[test], **dict(_seconds[test])}
            for test, wall in _wall.items()
        }
        Path(path).write_text(json.dumps(tests, indent=0))


# -- the benchmark ------------------------------------------------------------------------------


def by_file(tests: dict) -> dict[str, dict]:
    """Per-test records summed per test file."""
    files: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for test, record in tests.items():
        files[test.split("::")[0]].update(record)
    return {name: dict(counter) for name, counter in files.items()}


def compile_seconds(record: dict) -> float:
    return sum(record.get(phase, 0.0) for phase in COMPILE_EVENTS.values())


def run(quick: bool, out: Path, pytest_args: list[str] | None = None) -> dict:
    args = pytest_args or (["tests/test_norml.py"] if quick else ["tests"])
    with tempfile.TemporaryDirectory() as tmp:
        record_file = Path(tmp) / "tests.json"
        env = {
            **os.environ,
            "JAX_COMPILATION_CACHE_DIR": str(Path(tmp) / "cache"),
            RECORD_ENV: str(record_file),
        }
        command = [
            sys.executable,
            "-m",
            "pytest",
            *args,
            "-p",
            "benchmarks.suite_compiles",
            "-p",
            "no:cacheprovider",
            "-n",  # in this process, where the plugin listens (no xdist workers)
            "0",
        ]
        start = time.perf_counter()
        result = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - start
        summary = (result.stdout.strip().splitlines() or [""])[-1]
        if not record_file.exists():
            sys.exit(f"error: pytest wrote no record (exit {result.returncode}): {summary}")
        tests = json.loads(record_file.read_text())
    total_wall = sum(r["wall_s"] for r in tests.values())
    total_compile = sum(compile_seconds(r) for r in tests.values())
    print(f"pytest {' '.join(args)}: {summary} ({wall:.0f} s wall, empty compilation cache)")
    print(f"test time {total_wall:.0f} s, of it in-process JAX compile time {total_compile:.0f} s")
    rows = lambda records, n: [
        [name, f"{r['wall_s']:.1f}", f"{compile_seconds(r):.1f}", r.get("compiles", 0)]
        for name, r in sorted(records.items(), key=lambda item: -item[1]["wall_s"])[:n]
    ]
    headers = ["", "wall s", "compile s", "XLA compiles"]
    common.print_table("Test files, slowest first", ["file", *headers[1:]], rows(by_file(tests), 15))
    common.print_table("Tests, slowest first", ["test", *headers[1:]], rows(tests, 20))
    record = {
        "pytest_args": args,
        "pytest_exit": result.returncode,
        "pytest_summary": summary,
        "wall_s": wall,
        "test_s": total_wall,
        "compile_s": total_compile,
        "tests": tests,
    }
    common.write_record(out, "suite_compiles", record, quick)
    return record


@common.entry_point
def main() -> None:
    argv = sys.argv[1:]
    split = argv.index("--") if "--" in argv else len(argv)
    args = common.parser(__doc__.splitlines()[0]).parse_args(argv[:split])
    run(args.quick, args.out, argv[split + 1 :])


if __name__ == "__main__":
    main()
