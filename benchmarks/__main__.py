"""Run the benchmark suite: ``python -m benchmarks [--quick] [--out DIR] [--only NAME ...]``.

``--quick`` is a smoke run: small sizes, one repeat, and XLA's LLVM optimisation off
(``--xla_backend_optimization_level=0`` added to ``XLA_FLAGS`` unless it names a level), so that
it compiles sooner; its timings are not comparable with a full run's.
"""

from __future__ import annotations

import importlib
import os
import time
import traceback

from benchmarks import BENCHMARKS, common


@common.entry_point
def main() -> int:
    p = common.parser("Run every benchmark (or those named with --only); see benchmarks/RESULTS.md.")
    p.add_argument(
        "--only",
        nargs="+",
        choices=BENCHMARKS,
        default=list(BENCHMARKS),
        help="benchmarks to run, in this order",
    )
    p.add_argument(
        "--compile-repeats",
        type=int,
        default=None,
        help="measurements per entry point in compile_times (default: 1 quick, 2 full)",
    )
    args = p.parse_args()
    if args.quick and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
        # read when the backend starts (common.hardware() below), not when jax is imported
        os.environ["XLA_FLAGS"] = (
            f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()
        )
    hw = common.hardware()
    print(
        f"hardware: {hw['label']}; versions: {common.versions()}; load {hw['load_average_1min']:.1f}; "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        flush=True,
    )
    failed = []
    for name in args.only:
        start = time.perf_counter()
        print(f"\n===== {name} =====", flush=True)
        module = importlib.import_module(f"benchmarks.{name}")
        try:
            if name == "compile_times":
                module.run(args.quick, args.out, args.compile_repeats)
            else:
                module.run(args.quick, args.out)
        except Exception:  # one failing benchmark must not hide the others' results
            traceback.print_exc()
            failed.append(name)
        print(f"===== {name}: {time.perf_counter() - start:.1f} s =====", flush=True)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
