"""Every default experiment and the Walker benchmarks on one device, step by step, resumable;
one table per card (JSON and Markdown) in ``--out``.

    python -m benchmarks.gpu_all --out DIR [--only STEP ...] [--budget-s S] [--list]

Each step (:data:`STEPS`) runs in its own process (``python -m MODULE ARGS``), so that its device
memory is its own: the step's wall time, exit status, the device's memory peak
(``jax.devices()[0].memory_stats()``, none on a CPU), the host's peak resident memory, and the
run's ``stage_seconds`` (experiments) go to ``DIR/<card>/table.json`` and ``table.md``, where
``<card>`` is the device kind in lower case (``nvidia_h100_80gb_hbm3``, ``cpu``). A step that
finished is skipped when the command runs again.

Experiment steps write their run folder in ``DIR/<card>/runs/<step>`` and resume from it: with
``--budget-s`` such a step is started while at least its ``min_slice_s`` is left, stopped with
SIGINT when the budget is spent (the experiment keeps its finished chunks; ``--grace-s`` later it
is killed), and continued by the next command, its wall time summed over the segments. Other steps
rerun from the start and are started only when their estimate fits what is left. Steps that do
not fit are skipped; the command goes on to the next.

The run folders stay in ``--out``: a command that continues a step needs the folder the last one
wrote (on a machine kept between commands, a git-ignored folder such as ``runs/gpu_all``; copy
the tables out after each command). Exit status: 0 when every chosen step is done, 1 when one
failed, 3 when some are left; bad input: one line on stderr, status 2.

To add a step, append a row to :data:`STEPS` (:func:`experiment` for an experiment preset).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import resource
import runpy
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class Step:
    """One unit of work: ``python -m module *args`` (``{run}`` in an argument is replaced by the
    step's run folder). ``estimate_s``: its expected wall time on one H100 (a guess where never
    measured), which decides whether it fits a budget; ``min_slice_s``: for a step that resumes
    after a stop (an experiment), the least time left for which it is started, else None."""

    name: str
    module: str
    args: tuple[str, ...]
    estimate_s: float
    min_slice_s: float | None = None
    about: str = ""


def experiment(
    name: str,
    env: str,
    preset: str,
    seeds: int,
    estimate_s: float,
    min_slice_s: float = 120.0,
    extra: tuple[str, ...] = (),
) -> Step:
    """The step ``python -m experiments.<env> --preset <preset> --seeds <seeds> --out {run} *extra``."""
    return Step(
        name,
        f"experiments.{env}",
        ("--preset", preset, "--seeds", str(seeds), "--out", "{run}", *extra),
        estimate_s,
        min_slice_s,
        " ".join((f"{env} --preset {preset}, {seeds} seed{'s' * (seeds > 1)}", *extra)),
    )


STEPS: tuple[Step, ...] = (
    experiment("point", "point", "paper", 1, estimate_s=60),
    experiment("cartpole_paper_3", "cartpole", "paper", 3, estimate_s=200),
    experiment("cartpole_paper_5", "cartpole", "paper", 5, estimate_s=200),
    experiment("cartpole_tuned_5", "cartpole", "tuned", 5, estimate_s=200),
    Step(
        "walker_meta_iteration",
        "benchmarks.walker_meta_iteration",
        ("--out", "{run}"),
        estimate_s=240,
        about="benchmarks.walker_meta_iteration (horizons 200 and 1000, 1 and 3 seeds)",
    ),
    Step(
        "walker_throughput",
        "benchmarks.walker_throughput",
        ("--out", "{run}/walker_throughput.json", "--backends", "mjx", "warp"),
        estimate_s=300,
        about="benchmarks.walker_throughput --backends mjx warp (env steps/s against tasks)",
    ),
    experiment("walker_h200_5", "walker", "h200", 5, estimate_s=900, min_slice_s=240),
    experiment("walker_tuned_5", "walker", "tuned", 5, estimate_s=1500, min_slice_s=240),
    experiment("cartpole_tuned_5_seeds5-9", "cartpole", "tuned", 5, estimate_s=200, extra=("--seed", "5")),
    experiment(
        "walker_tuned_5_noise_0.25",
        "walker",
        "tuned",
        5,
        estimate_s=300,
        extra=(
            "--reuse-training-from",
            "results/outer_update_gpu/walker_tuned",
            "--eval.imagination-noise",
            "0.25",
        ),
    ),
    Step(
        "point_outer_search",
        "experiments.outer_search",
        (
            "point",
            "--out",
            "{run}",
            "--seeds",
            "2",
            "--only",
            "reference",
            "k1_constant",
            "k3_lr2e-3",
            "k5_lr6e-4",
        ),
        estimate_s=800,
        min_slice_s=240,
        about="experiments.outer_search point (4 candidates, 2 seeds, 1000 iterations a candidate)",
    ),
    experiment("walker_paper_3", "walker", "paper", 3, estimate_s=1500, min_slice_s=240),
)
"""The steps, in the order they run."""


def card_slug(kind: str) -> str:
    """A device kind as a folder name: ``NVIDIA H100 80GB HBM3`` -> ``nvidia_h100_80gb_hbm3``."""
    slug = "".join(c if c.isalnum() else "_" for c in kind.lower())
    return "_".join(part for part in slug.split("_") if part) or "device"


def probe_device() -> str:
    """The first device's kind, asked of a fresh process that allocates nothing on the device
    (this process keeps the device free for the steps)."""
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false")
    code = "import jax; d = jax.devices()[0]; print(d.platform, '|', d.device_kind)"
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    if done.returncode:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"error: cannot start jax to name the device: {last}")
    platform, kind = (part.strip() for part in done.stdout.strip().splitlines()[-1].split("|", 1))
    return "cpu" if platform == "cpu" else kind


# ---------------------------------------------------------------------------------------------
# The child: one step in this process, its device memory peak written at exit.


def child(module: str, args: list[str], stats_path: Path) -> int:
    """Run ``python -m module *args`` in this process; write ``{"exit", "device",
    "device_memory"}`` to ``stats_path`` at the end, however it ends."""
    code: int = 0
    sys.argv = [module, *args]
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as stop:
        code = stop.code if isinstance(stop.code, int) else (0 if stop.code is None else 1)
    except KeyboardInterrupt:
        code = 130
    except BaseException:
        code = 1
        raise
    finally:
        stats: dict = {
            "exit": code,
            "host_peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        }
        jax = sys.modules.get("jax")  # a step that never imported jax has no device to report
        if jax is not None:
            try:
                from mwcnp_jax.provenance import device_memory

                stats["device"] = str(jax.devices()[0].device_kind)
                stats["device_memory"] = device_memory()
            except Exception as err:  # the stats must not hide the step's own exit
                stats["stats_error"] = repr(err)
        stats_path.write_text(json.dumps(stats) + "\n")
    return code


# ---------------------------------------------------------------------------------------------
# The parent: the table, the budget, the steps in child processes.


def load_table(path: Path) -> dict:
    if not path.exists():
        return {"steps": {}}
    try:
        table = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise SystemExit(f"error: cannot read {path}: {err}") from None
    if not isinstance(table, dict) or not isinstance(table.get("steps"), dict):
        raise SystemExit(f"error: {path} is not a step table (no 'steps' object)")
    return table


def write_table(folder: Path, table: dict) -> None:
    """``table.json`` and ``table.md`` in ``folder``, each written whole (a temporary file
    renamed)."""
    for name, text in (("table.json", json.dumps(table, indent=1) + "\n"), ("table.md", markdown(table))):
        tmp = folder / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(folder / name)


def _gib(n: float | None) -> str:
    return "" if n is None else f"{n / 2**30:.2f}"


def markdown(table: dict) -> str:
    lines = [
        f"# Steps on {table.get('device', '?')}",
        "",
        f"Command: `{table.get('command', '')}`; jax {table.get('jax', '?')}; updated {table.get('updated_utc', '')}.",
        "Wall time summed over a step's segments (a resumed step compiles again in each);",
        "device peak: the largest `peak_bytes_in_use` of the step's process(es).",
        "",
        "| step | what | status | wall s | segments | device peak GiB | of GiB | host peak RSS GiB | stage seconds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in table["steps"].items():
        stages = ", ".join(f"{k} {v:.0f}" for k, v in (row.get("stage_seconds") or {}).items())
        lines.append(
            f"| {name} | {row.get('about', '')} | {row['status']} | {row['wall_s']:.1f} | "
            f"{len(row['segments'])} | {_gib(row.get('device_peak_bytes'))} | "
            f"{_gib(row.get('device_bytes_limit'))} | {_gib(row.get('host_peak_rss_bytes'))} | {stages} |"
        )
    return "\n".join(lines) + "\n"


def run_segment(step: Step, run_dir: Path, timeout_s: float | None, grace_s: float) -> dict:
    """Run ``step`` in a child process, SIGINT after ``timeout_s - grace_s`` seconds (None: no
    limit), SIGKILL at ``timeout_s`` -> the segment's record."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    stats_path = run_dir.parent / f".{step.name}.stats.json"
    stats_path.unlink(missing_ok=True)
    args = [arg.replace("{run}", str(run_dir)) for arg in step.args]
    command = [sys.executable, "-m", "benchmarks.gpu_all", "--child", str(stats_path), step.module, *args]
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))
    )
    print(f"[gpu_all] {step.name}: python -m {step.module} {' '.join(args)}", flush=True)
    start = time.perf_counter()
    child_process = subprocess.Popen(command, cwd=ROOT, env=env)
    stopped = False
    try:
        child_process.wait(timeout=None if timeout_s is None else max(timeout_s - grace_s, 0.0))
    except subprocess.TimeoutExpired:
        stopped = True
        print(f"[gpu_all] {step.name}: budget spent, stopping it (SIGINT)", flush=True)
        child_process.send_signal(signal.SIGINT)
        try:
            child_process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            child_process.kill()
            child_process.wait()
    except KeyboardInterrupt:
        child_process.send_signal(signal.SIGINT)
        child_process.wait()
        raise
    wall = time.perf_counter() - start
    try:
        stats = json.loads(stats_path.read_text())
    except (OSError, ValueError):
        stats = {}
    stats_path.unlink(missing_ok=True)
    return {
        "wall_s": round(wall, 2),
        "exit": child_process.returncode,
        "stopped": stopped,
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "device_memory": stats.get("device_memory"),
        "host_peak_rss_bytes": stats.get("host_peak_rss_bytes"),
    }


def update_row(row: dict, step: Step, segment: dict, run_dir: Path) -> dict:
    """The step's row with ``segment`` added: status, summed wall time, memory peaks."""
    segments = [*row.get("segments", []), segment]
    peaks = [m for s in segments for m in (s.get("device_memory") or [])[:1]]
    if segment["exit"] == 0:
        status = "done"
    elif segment["stopped"] and step.min_slice_s is not None:
        status = "partial"
    else:
        status = "stopped" if segment["stopped"] else f"failed (exit {segment['exit']})"
    new = {
        "about": step.about or f"python -m {step.module}",
        "command": f"python -m {step.module} " + " ".join(step.args),
        "status": status,
        "wall_s": round(sum(s["wall_s"] for s in segments), 2),
        "segments": segments,
        "device_peak_bytes": max((p["peak_bytes_in_use"] for p in peaks), default=None),
        "device_bytes_limit": max((p["bytes_limit"] for p in peaks), default=None),
        "host_peak_rss_bytes": max((s["host_peak_rss_bytes"] or 0 for s in segments), default=None) or None,
    }
    results = run_dir / "results.json"
    if status == "done" and results.exists():
        with contextlib.suppress(OSError, ValueError):
            new["stage_seconds"] = json.loads(results.read_text()).get("stage_seconds")
    return new


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line on stderr, exit status 2
        self.exit(2, f"error: {message}\n")


def parse_args(argv: list[str] | None, steps: tuple[Step, ...]) -> argparse.Namespace:
    p = _Parser(prog="python -m benchmarks.gpu_all", description=(__doc__ or "").splitlines()[0])
    p.add_argument("--out", type=Path, help="folder of the tables and run folders (one subfolder per card)")
    p.add_argument("--only", nargs="+", metavar="STEP", help="these steps, in the table's order")
    p.add_argument("--list", action="store_true", help="print the steps and, with --out, their status")
    p.add_argument(
        "--budget-s",
        type=float,
        default=None,
        help="seconds this command may take, a step's stop included (default: no limit)",
    )
    p.add_argument(
        "--grace-s", type=float, default=60.0, help="seconds between a stop's SIGINT and SIGKILL (default 60)"
    )
    p.add_argument("--redo", action="store_true", help="run the chosen steps again even if done")
    p.add_argument(
        "--device", help="the card's name for the table's folder, in place of asking jax (a fresh process)"
    )
    args = p.parse_args(argv)
    names = [s.name for s in steps]
    unknown = [n for n in args.only or () if n not in names]
    if unknown:
        p.error(f"unknown step {unknown[0]!r}; choose from {', '.join(names)}")
    if args.budget_s is not None and args.budget_s <= 0:
        p.error(f"--budget-s must be positive, got {args.budget_s:g}")
    if args.grace_s < 0:
        p.error(f"--grace-s must be at least 0, got {args.grace_s:g}")
    if args.out is None and not args.list:
        p.error("name the output folder: --out DIR")
    return args


def main(argv: list[str] | None = None, steps: tuple[Step, ...] = STEPS) -> int:
    """The command line; ``steps`` replaces :data:`STEPS` (tests). Exit status 0 when every
    chosen step is done, 1 when one failed, 3 when some are left (not fitting, or stopped)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--child"]:
        return child(argv[2], argv[3:], Path(argv[1]))
    start = time.perf_counter()
    args = parse_args(argv, steps)
    chosen = [s for s in steps if args.only is None or s.name in args.only]
    folder = table = None
    if args.out is not None:
        device = args.device or probe_device()
        folder = args.out / card_slug(device)
        folder.mkdir(parents=True, exist_ok=True)
        table = load_table(folder / "table.json")
        table.update(device=device)
    if args.list:
        for s in chosen:
            status = (table or {"steps": {}})["steps"].get(s.name, {}).get("status", "not run")
            kind = "resumable" if s.min_slice_s is not None else "reruns"
            print(f"{s.name:24s} ~{s.estimate_s:5.0f} s  {kind:9s}  {status:12s}  {s.about}")
        return 0
    assert folder is not None and table is not None
    import importlib.metadata

    table.update(
        command="python -m benchmarks.gpu_all " + " ".join(argv), jax=importlib.metadata.version("jax")
    )
    left_over = failed = False
    for step in chosen:
        row = table["steps"].get(step.name, {})
        if row.get("status") == "done" and not args.redo:
            print(f"[gpu_all] {step.name}: done before ({row['wall_s']:.1f} s), skipped", flush=True)
            continue
        if args.redo and row.get("status") == "done":
            row = {}
        left = None if args.budget_s is None else args.budget_s - (time.perf_counter() - start)
        need = step.min_slice_s if step.min_slice_s is not None else step.estimate_s
        if left is not None and left - args.grace_s < need:
            print(
                f"[gpu_all] {step.name}: needs ~{need:.0f} s, {max(left, 0):.0f} s left; skipped", flush=True
            )
            left_over = True
            continue
        run_dir = folder / "runs" / step.name
        if step.min_slice_s is None and row.get("status") not in (None, "done"):
            row = {}  # a step that cannot resume starts again; its earlier segments are dropped
        segment = run_segment(step, run_dir, left, args.grace_s)
        table["steps"][step.name] = update_row(row, step, segment, run_dir)
        table["updated_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        write_table(folder, table)
        status = table["steps"][step.name]["status"]
        print(f"[gpu_all] {step.name}: {status}, {segment['wall_s']:.1f} s", flush=True)
        failed |= status.startswith("failed")
        left_over |= status != "done"
    write_table(folder, table)
    print(f"[gpu_all] table: {folder / 'table.md'}", flush=True)
    return 1 if failed else 3 if left_over else 0


if __name__ == "__main__":
    raise SystemExit(main())
