"""The command line shared by every experiment: ``--preset NAME`` picks a config, then tyro
generates the remaining flags from :class:`mwcnp_jax.config.ExperimentConfig`, with the preset's
values as defaults. Errors in the input end with one line on stderr and exit status 2 (usage) or
1 (run).

:func:`entry_point` is the boundary of every tool's ``main`` (the experiments, report, compare,
render, the Walker tools, the benchmarks): a backend that does not start, a precision setting
mwcnp_jax does not run in, and every error the library raises (:class:`mwcnp_jax.errors.MwcnpError`,
``ValueError``, ``OSError``) end in one ``error:`` line and a non-zero exit."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import io
import os
import shlex
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, NoReturn, ParamSpec, Protocol, TypeVar

import tyro

from mwcnp_jax import compilation_cache
from mwcnp_jax.config import ExperimentConfig
from mwcnp_jax.errors import MwcnpError
from mwcnp_jax.experiment.run import run_experiment
from mwcnp_jax.experiment.status import RunStatus
from mwcnp_jax.norml import with_reference_algorithm
from mwcnp_jax.sharding import backend_failure, check_precision

EXPERIMENTS = ("point", "cartpole", "walker")
"""The experiments, by environment name: each is the module ``experiments.<name>``, with its
``SPEC`` and ``main``."""


def split_tool_argv(argv: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """A tool's command line ``[own flags] [-- experiment flags]`` -> (own, experiment flags)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        return argv, []
    cut = argv.index("--")
    return argv[:cut], argv[cut + 1 :]


def run_config(
    presets: dict[str, ExperimentConfig], run: Path, argv: Sequence[str], prog: str
) -> ExperimentConfig:
    """The config of the finished run in ``run`` (its ``config.json``), with the flags ``argv``
    on top (eval.* flags; a training field changed by a flag is refused when the run is loaded).
    With ``--preset NAME`` in ``argv`` the preset is the base instead, as for the experiment."""
    if any(arg == "--preset" or arg.startswith("--preset=") for arg in argv):
        return parse_config(presets, argv, prog)
    from mwcnp_jax.io import FileFormatError, read_json
    from mwcnp_jax.runs import config_from_record

    spec = next(iter(presets.values())).spec
    try:
        base = config_from_record(read_json(Path(run) / "config.json", "run config"), spec)
    except (FileFormatError, OSError, KeyError, TypeError, ValueError) as err:
        fail(f"cannot read the config of run {run}: {err}")
    return parse_config({"run": base}, argv, prog, default_preset="run")


def parse_config(
    presets: dict[str, ExperimentConfig], argv: Sequence[str] | None, prog: str, default_preset: str = "paper"
) -> ExperimentConfig:
    """``--preset NAME`` (default ``default_preset``), ``--norml-config NAME`` (see
    ``ExperimentConfig.norml_config``), ``--no-compilation-cache`` (sets
    ``MWCNP_JAX_COMPILATION_CACHE=0`` in this process, see :mod:`mwcnp_jax.compilation_cache`),
    then tyro flags for the config fields."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog=prog, add_help=False)
    parser.add_argument("--preset", default=default_preset)
    parser.add_argument("--norml-config", default=None)
    parser.add_argument("--no-compilation-cache", action="store_true")
    known, rest = parser.parse_known_args(argv)
    if known.no_compilation_cache:
        os.environ[compilation_cache.ENV_SWITCH] = "0"
    if known.preset not in presets:
        fail(f"unknown preset {known.preset!r}; choose one of {', '.join(presets)}", status=2)
    if known.norml_config is not None:  # before tyro, so that --norml.* flags override it
        chosen = presets[known.preset]
        try:
            norml = with_reference_algorithm(chosen.norml, known.norml_config, chosen.env.name)
        except ValueError as err:
            fail(str(err), status=2)
        presets = {
            **presets,
            known.preset: dataclasses.replace(chosen, norml=norml, norml_config=known.norml_config),
        }
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(
                _preset_and_config(presets, known.preset, default_preset),
                args=rest,
                prog=prog,
                description=f"Flags below show the values of preset {known.preset!r}. "
                "--no-compilation-cache: compile afresh, without the persistent compilation cache "
                f"(default folder {compilation_cache.default_cache_dir()}).",
            )
    except ValueError as err:  # a config's own validation (e.g. a negative size)
        fail(str(err), status=2)
    except SystemExit as exit_:
        if exit_.code in (0, None):
            sys.stderr.write(captured.getvalue())
            raise
        fail(_first_error_line(captured.getvalue()), status=2)


def _preset_and_config(presets: dict[str, ExperimentConfig], chosen: str, default_preset: str):
    """A function of ``--preset`` and the config's flags (unprefixed) -> the config, for tyro:
    so that ``--help`` lists ``--preset`` and its choices among the options. ``--preset`` itself
    is read before (it sets the other flags' defaults); here it only documents itself."""

    def preset_and_config(preset: str, cfg: ExperimentConfig) -> ExperimentConfig:
        return cfg

    default = presets[chosen]
    preset_help = f"The config whose values the flags below default to (without --preset: {default_preset})."
    # types built at run time (the presets' names, the environment's class), read by tyro; mypy
    # checks a subscript of a type as a static type, which these are not
    names: Any = Literal[tuple(presets)]  # type: ignore[misc]
    config_type: Any = ExperimentConfig[type(default.env)]  # type: ignore[misc]
    preset_and_config.__annotations__ = {
        "preset": Annotated[names, tyro.conf.arg(help=preset_help)],
        "cfg": Annotated[config_type, tyro.conf.arg(name="")],
        "return": ExperimentConfig,
    }
    preset_and_config.__defaults__ = (chosen, default)
    return preset_and_config


def _first_error_line(tyro_message: str) -> str:
    """tyro's boxed usage error (unicode or ASCII box) as one line: ``title: message``, the
    message being the box's first paragraph (wrapped lines joined)."""
    edges = "│|╭╰╮╯+ "
    lines = [line.strip().strip(edges) for line in tyro_message.splitlines()]
    is_rule = lambda line: not line.strip("─-= ")
    lines = [line for line in lines if line]
    while lines and is_rule(lines[0]):
        lines.pop(0)
    if not lines:
        return "invalid command line"
    title, body = lines[0].strip("─- "), list[str]()
    for line in lines[1:]:
        if is_rule(line) and body:
            break
        if not is_rule(line):
            body.append(line.strip())
    message = " ".join(body)
    return message if message.startswith(title) or not title else f"{title}: {message}" if message else title


def fail(message: str, status: int = 1) -> NoReturn:
    """Print ``error: message`` as the last line on stderr and exit with ``status``."""
    close_progress_bars()
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(status)


def close_progress_bars() -> None:
    """Close every open tqdm bar (which ends its line), so that what is printed next starts on a
    fresh line and no bar redraws after it."""
    from tqdm import tqdm

    for bar in list(getattr(tqdm, "_instances", ())):
        bar.close()
    sys.stderr.flush()


@contextlib.contextmanager
def default_prng(impl: str):
    """JAX's default PRNG is ``impl`` inside the block, and what it was before after it.

    A run's task set is drawn from ``PRNGKey(task_seed)`` under the run's ``prng_impl``, so every
    tool that rebuilds a run's tasks (its evaluation, its figures, its videos) does so in here.
    """
    import jax

    previous_impl = jax.config.values["jax_default_prng_impl"]
    jax.config.update("jax_default_prng_impl", impl)
    try:
        yield
    finally:
        jax.config.update("jax_default_prng_impl", previous_impl)


@contextlib.contextmanager
def boundary():
    """The block's failures as one ``error:`` line on stderr and a non-zero exit (``fail``).

    Refused before the block runs: JAX in 64-bit mode (``JAX_ENABLE_X64``). Turned into one line:
    every :class:`~mwcnp_jax.errors.MwcnpError` and ``ValueError`` (its message), an ``OSError``
    (its reason and file), Ctrl-C (exit 130), and any other exception raised while no JAX backend
    can start (the backend's failure: jax reports some as a bare ``AssertionError``).
    ``SystemExit`` passes through; any other exception is re-raised as it is."""
    try:
        check_precision()
        yield
    except SystemExit:
        raise
    except KeyboardInterrupt:
        fail("interrupted; run the same command again to resume", status=130)
    except (MwcnpError, ValueError) as err:
        fail(one_line(str(err)) or type(err).__name__)
    except OSError as err:
        fail(f"{err.strerror or err}: {getattr(err, 'filename', '') or ''}".rstrip(": "))
    except Exception:
        failure = backend_failure()
        if failure is None:
            raise
        fail(str(failure))


def stopped(message: str) -> None:
    """Print ``stopped: message`` as the last line on stderr: a run that ended unfinished as asked
    (exit 0)."""
    close_progress_bars()
    print(f"stopped: {message}", file=sys.stderr, flush=True)


def one_line(message: str) -> str:
    """``message`` with its lines joined by spaces."""
    return " ".join(line.strip() for line in message.splitlines() if line.strip())


_P = ParamSpec("_P")
_R = TypeVar("_R")


def entry_point(main: Callable[_P, _R]) -> Callable[_P, _R | None]:
    """``main`` (a tool's command-line entry point) run inside :func:`boundary`; the wrapped
    function returns ``main``'s value, or None where the boundary ended a stopped run."""

    @functools.wraps(main)
    def guarded(*args: _P.args, **kwargs: _P.kwargs) -> _R | None:
        with boundary():
            return main(*args, **kwargs)
        return None  # not reached: the boundary ends every failure with an exit

    return guarded


def run_main(cfg, run: Callable[[], object]) -> None:
    """Run an experiment under ``cfg.prng_impl`` inside :func:`boundary`, with the persistent
    compilation cache on unless switched off (:func:`mwcnp_jax.compilation_cache.enable`)."""
    compilation_cache.enable()
    with boundary(), default_prng(cfg.prng_impl):
        run()


class ExperimentMain(Protocol):
    """An experiment's command-line entry point: ``main(argv=None)``."""

    def __call__(self, argv: Sequence[str] | None = None) -> None: ...


def experiment_main(presets: dict[str, ExperimentConfig], prog: str) -> ExperimentMain:
    """The command-line entry point of an experiment: ``main(argv)`` parses ``argv`` (default
    ``sys.argv[1:]``) against ``presets`` and runs the chosen config."""

    @entry_point
    def main(argv: Sequence[str] | None = None) -> None:
        argv = list(sys.argv[1:] if argv is None else argv)
        cfg = parse_config(presets, argv, prog)
        command = " ".join([prog, shlex.join(argv)]).strip()

        def run_and_report() -> None:
            result = run_experiment(cfg, command)
            if result.status is RunStatus.SHARE_STORED:  # done as asked: the other shares finish the run
                stopped(result.message)
            else:
                report_run(cfg.out)

        run_main(cfg, run_and_report)

    return main


def report_run(out: Path) -> None:
    """Print the finished run's results table (its results.md) and where the run is."""
    close_progress_bars()
    print((Path(out) / "results.md").read_text().rstrip())
    print(f"\nResults, figures and logs in {Path(out).resolve()}")
