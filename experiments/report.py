"""Redraw a finished run's figures from its stored results: ``python -m experiments.report RUN [RUN ...]``.

Reads ``RUN/config.json`` and ``RUN/results.json`` (no training, no evaluation) and writes every
figure of the run's experiment that the record holds the data of into ``RUN/figures/``; figures of
rollouts (the point trajectories) need the evaluation and are left as they are. Then prints the
run's paired differences, recomputed from the stored per-task results with this version's pairs
(``mwcnp_jax.results.record.paired_rows``: the methods' comparisons and how much of the adaptation comes
from data), so a run recorded before a pair was added shows it too. With ``--table`` it also
rewrites ``RUN/results.md`` with them (``results.json`` is left as the run wrote it).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from experiments.cli import default_prng, entry_point, fail
from mwcnp_jax.envs.base import Environment
from mwcnp_jax.io import FileFormatError, atomic_write_text, read_json
from mwcnp_jax.results.migrate import upgrade_results
from mwcnp_jax.runs import env_from_record
from mwcnp_jax.schemas import RESULTS, check


def experiment_spec(env_name: str):
    """The ``ExperimentSpec`` of the experiment that runs ``env_name``."""
    import importlib

    try:
        return importlib.import_module(f"experiments.{env_name}").SPEC
    except (ModuleNotFoundError, AttributeError):
        raise ValueError(f"no experiment runs environment {env_name!r}") from None


def read_finished(run: Path) -> tuple[Environment, str, dict]:
    """The env (as ``load_run`` reads it: fields older versions wrote are left out), the PRNG
    implementation and the ``results.json`` record (in the current shape,
    :func:`~mwcnp_jax.results.migrate.upgrade_results`) of the finished run in ``run``."""
    config = read_json(run / "config.json", "run config")
    record = read_json(run / "results.json", "results")
    finished = isinstance(record, dict) and {"env", "metric", "rows", "target_task_ids"} <= record.keys()
    if not finished or not isinstance(config, dict) or not {"env", "prng_impl"} <= config.keys():
        raise FileFormatError(f"{run} does not hold a finished run (config.json and results.json)")
    check(record, RESULTS, f"results {run / 'results.json'}")
    try:
        env = env_from_record(config["env"])
    except (KeyError, TypeError) as err:
        raise FileFormatError(
            f"run config {run / 'config.json'}: its env section is not an environment's ({err})"
        ) from None
    check_results_tasks(record, tuple(env.target_task_ids), run / "results.json")
    return env, config["prng_impl"], upgrade_results(record)


def check_results_tasks(record: dict, target_task_ids: tuple[int, ...], path: Path) -> None:
    """Refuse (``FileFormatError`` naming ``path``) a results ``record`` whose target tasks are
    not ``target_task_ids`` (those of its run's config) or whose rows hold another number of
    per-task values than it has target tasks."""
    ids = [int(i) for i in record["target_task_ids"]]
    if ids != list(target_task_ids):
        raise FileFormatError(
            f"results {path}: its {len(ids)} target tasks are not the {len(target_task_ids)} "
            "of its run's config.json (results of another config?)"
        )
    for row in record["rows"]:
        if len(row["per_task"]) != len(ids):
            raise FileFormatError(
                f"results {path}: row {row['setting']} {row['method']} holds {len(row['per_task'])} "
                f"per-task values for {len(ids)} target tasks"
            )


def redraw(run: Path, env: Environment, spec, prng_impl: str, record: dict) -> list[str]:
    """Redraw ``run``'s figures from its ``record`` -> the names of the figures drawn."""
    from mwcnp_jax.results import figures

    with default_prng(prng_impl):  # the task parameters the figures are drawn against
        return figures.write_figures(env, spec, None, record, run / "figures")


def this_version() -> str:
    """The checkout's commit as a table's note names it ("commit abc1234", "(dirty)" where tracked
    files differ from it): taken before any table is rewritten, since the rewrites dirty it."""
    from mwcnp_jax import provenance

    git = provenance.git_commit()
    if git is None:
        return "an unknown version"
    return f"commit {git['commit'][:7]}{' (dirty)' if git['dirty'] else ''}"


def rewrite_table(run: Path, spec, record: dict, paired: list[dict], version: str) -> Path:
    """Rewrite ``run/results.md`` from its ``record`` with ``paired`` (this version's paired rows,
    ``paired_rows``), and say so at its end (``version``: :func:`this_version`)
    -> the path written."""
    from mwcnp_jax.results.tables import markdown_table

    table = markdown_table({**record, "paired": paired}, spec)
    note = f"Table rewritten from results.json by `python -m experiments.report --table` at {version}."
    path = run / "results.md"
    atomic_write_text(path, f"{table.rstrip()}\n\n{note}\n")
    return path


@entry_point
def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.report", description=__doc__.split("\n\n")[1]
    )
    parser.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="a finished run folder")
    parser.add_argument(
        "--table",
        action="store_true",
        help="also rewrite RUN/results.md with the recomputed paired differences",
    )
    args = parser.parse_args(argv)
    from mwcnp_jax.results.record import paired_rows
    from mwcnp_jax.results.tables import paired_lines

    version = this_version() if args.table else ""
    for run in args.runs:
        try:
            env, prng_impl, record = read_finished(run)
            spec = experiment_spec(env.name)
            drawn = redraw(run, env, spec, prng_impl, record)
            paired = paired_rows(record)
            table = rewrite_table(run, spec, record, paired, version) if args.table else None
        except (FileFormatError, ValueError, TypeError) as err:
            fail(f"{run}: {err}")
        except OSError as err:  # a read-only run folder, a full disk
            fail(
                f"{run}: cannot write {getattr(err, 'filename', None) or 'its files'} ({err.strerror or err})"
            )
        print(f"{run / 'figures'}: {', '.join(drawn)}")
        print("\n".join(line for line in paired_lines(paired) if line))
        if table is not None:
            print(f"wrote {table}")


if __name__ == "__main__":
    main(sys.argv[1:])
