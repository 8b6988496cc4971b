"""The benchmark suite: ``python -m benchmarks [--quick] [--out DIR] [--only NAME ...]``.

One module per benchmark (each also runs alone as ``python -m benchmarks.<name>``); every one
prints its tables and writes a JSON record (hardware, library versions, the exact command,
timings) to ``--out`` (default ``runs/benchmarks/``, git-ignored; the committed records are in
``benchmarks/results/``). ``benchmarks/RESULTS.md`` collects the
measured tables.
"""

BENCHMARKS = (
    "meta_iteration",
    "cnp_throughput",
    "hallucination",
    "compile_times",
    "seeds",
    "outer_update",
)
