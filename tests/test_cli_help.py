"""``--help`` explains: every flag has a help line, fixed choices are listed, ``--preset`` is an
option."""

import re

import pytest

from experiments import cartpole, point, walker


def help_text(capsys, main, argv=()) -> str:
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--help"])
    assert exit_.value.code in (0, None)
    return capsys.readouterr().out


def options(text: str) -> dict[str, str]:
    """``--flag`` -> its help text (the lines below it up to the next flag), box borders removed."""
    lines = [line.strip("│ ").rstrip() for line in text.splitlines()]
    found, current = {}, None
    for line in lines:
        flag = re.match(r"(--[a-z][\w.-]*)", line)
        if flag:
            current = flag.group(1)
            found[current] = ""
        elif current and line and not line.startswith(("╰", "╭", "─")):
            found[current] += " " + line
    return {flag: text.strip() for flag, text in found.items()}


EXPERIMENTS = [point, cartpole, walker]
# Facts of an environment, not settings: class constants, not --env.* flags.
FIXED_ENV_FACTS = {"--env.name", "--env.obs-dim", "--env.act-dim", "--env.task-parameter-label"}


@pytest.mark.parametrize("experiment", EXPERIMENTS, ids=lambda m: m.__name__)
def test_every_flag_has_a_help_line(capsys, monkeypatch, experiment):
    monkeypatch.setenv("COLUMNS", "100")
    flags = options(help_text(capsys, experiment.main))
    assert "--preset" in flags and "--norml.n-iterations" in flags and "--eval.n-seeds" in flags
    undocumented = [
        flag
        for flag, text in flags.items()
        if flag != "--help" and not re.sub(r"\(default: .*\)$", "", text).strip()
    ]
    assert not undocumented, f"flags without a help line: {undocumented}"


@pytest.mark.parametrize("experiment", EXPERIMENTS, ids=lambda m: m.__name__)
def test_fixed_env_facts_are_not_flags(capsys, monkeypatch, experiment):
    monkeypatch.setenv("COLUMNS", "100")
    assert not FIXED_ENV_FACTS & set(options(help_text(capsys, experiment.main)))


def test_fixed_choices_are_listed(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    text = help_text(capsys, point.main)
    for listed in (
        "--preset {paper,tuned,quick}",
        "--norml.variant {norml,maml,dr}",
        "--norml.policy-activation {tanh,relu,identity}",
        "--prng-impl {threefry2x32,rbg,unsafe_rbg}",
        "--cnp.compute-dtype {float32,bfloat16}",
    ):
        assert listed in text, listed


def test_help_shows_the_chosen_presets_values(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    flags = options(help_text(capsys, point.main, ["--preset", "quick"]))
    assert "(default: 200)" in flags["--norml.n-iterations"]
    assert "(default: quick)" in flags["--preset"]


def test_a_tools_own_flags_are_split_from_the_experiments_at_the_double_dash():
    from experiments.cli import split_tool_argv

    assert split_tool_argv(["run", "--task", "3"]) == (["run", "--task", "3"], [])
    assert split_tool_argv(["run", "--", "--env.backend", "mujoco"]) == (["run"], ["--env.backend", "mujoco"])
    assert split_tool_argv(["run", "--"]) == (["run"], [])
