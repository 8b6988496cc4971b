"""``python -m experiments ENV [flags]``: run the experiment of environment ENV."""

from __future__ import annotations

import importlib
import sys

from experiments.cli import EXPERIMENTS, entry_point, fail


@entry_point
def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-"):
        fail(
            f"name an environment first: python -m experiments {{{','.join(EXPERIMENTS)}}} [flags]", status=2
        )
    name, rest = argv[0], argv[1:]
    if name not in EXPERIMENTS:
        fail(f"unknown environment {name!r}; choose one of {', '.join(EXPERIMENTS)}", status=2)
    importlib.import_module(f"experiments.{name}").main(rest)


if __name__ == "__main__":
    main()
