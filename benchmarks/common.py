"""Shared helpers for the benchmarks: hardware and version records, timing, tables, JSON."""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import jax

from experiments.cli import entry_point
from mwcnp_jax import provenance
from mwcnp_jax.provenance import command

WalkerBackend = Literal["auto", "mjx", "mujoco", "warp"]
"""The values of ``WalkerEnv.backend``."""

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "runs" / "benchmarks"
"""Where the JSON records go without ``--out``: ``runs/benchmarks/``, git-ignored (the committed
records are in ``benchmarks/results/``: ``--out benchmarks/results``)."""


def on_gpu() -> bool:
    return jax.default_backend() == "gpu"


def cpu_model() -> tuple[str, int]:
    """CPU model name and number of logical cores from /proc/cpuinfo."""
    model, cores = platform.processor() or "unknown", 0
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    cores += 1
    except OSError:
        pass
    return model, cores or (os.cpu_count() or 0)


def hardware() -> dict:
    model, cores = cpu_model()
    device = jax.devices()[0]
    record = {
        "backend": jax.default_backend(),
        "cpu_model": model,
        "cpu_cores": cores,
        "device_kind": device.device_kind,
        "n_devices": jax.device_count(),
        "load_average_1min": os.getloadavg()[0],
    }
    record["label"] = (
        f"{device.device_kind} (1 of {jax.device_count()} GPU)"
        if on_gpu()
        else f"{model}, {cores} cores (CPU backend)"
    )
    return record


def versions(extra: tuple[str, ...] = ()) -> dict:
    """Python and the stack's package versions (None where not installed), plus ``extra``."""
    return provenance.versions(("jax", "jaxlib", "flax", "optax", "numpy", *extra))


def block(tree: Any) -> Any:
    return jax.block_until_ready(tree)


def time_call(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict:
    """Time ``fn()`` (its result blocked on) ``repeats`` times after ``warmup`` calls.

    Returns ``{"median_s", "min_s", "times_s"}``.
    """
    for _ in range(warmup):
        block(fn())
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - start)
    return {"median_s": statistics.median(times), "min_s": min(times), "times_s": times}


def fmt_table(headers: list[str], rows: list[list[Any]]) -> str:
    """A Markdown table (also readable in a terminal)."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(cells[0]), sep, *map(line, cells[1:])])


def print_table(title: str, headers: list[str], rows: list[list[Any]]) -> str:
    text = fmt_table(headers, rows)
    print(f"\n### {title}\n\n{text}\n", flush=True)
    return text


def record_path(out_dir: Path, name: str, quick: bool) -> Path:
    """``out_dir/<name>[_quick]_<backend>.json``: a smoke run never replaces a full record."""
    return Path(out_dir) / f"{name}{'_quick' if quick else ''}_{jax.default_backend()}.json"


def write_record(out_dir: Path, name: str, record: dict, quick: bool) -> Path:
    """Write ``record`` with hardware, versions and command to ``out_dir/<name>[_quick]_<backend>.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    full = {
        "benchmark": name,
        "quick": quick,
        "command": command(),
        "hardware": hardware(),
        "versions": versions(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **record,
    }
    path = record_path(out_dir, name, quick)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(full, indent=1, default=float) + "\n")
    tmp.replace(path)
    print(f"[{name}] wrote {path}", flush=True)
    return path


@entry_point
def main(run: Callable[[bool, Path], Any], description: str) -> None:
    """The command line of one benchmark module: ``--quick`` and ``--out``, then ``run``."""
    args = parser(description).parse_args()
    run(args.quick, args.out)


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--quick", action="store_true", help="smoke run: small sizes, few repeats")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder for the JSON records")
    return p


def fmt_s(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:.0f} us"
    if seconds < 1:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


def fmt_rate(x: float) -> str:
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if x >= scale:
            return f"{x / scale:.2f} {unit}"
    return f"{x:.0f}"
