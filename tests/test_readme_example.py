"""The code blocks of README.md and docs/ that a test runs, marked ``<!-- example: NAME -->``."""

import math
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PAGES = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))


def example_block(name: str) -> tuple[str, Path]:
    """The code of the ``<!-- example: name -->`` block and the page that holds it (one page)."""
    pattern = rf"<!-- example: {re.escape(name)} -->\s*```python\n(.*?)```\s*<!-- /example -->"
    found = [(m.group(1), page) for page in PAGES for m in re.finditer(pattern, page.read_text(), re.S)]
    assert len(found) == 1, f"{len(found)} examples named {name!r} in README.md and docs/ (want one)"
    return found[0]


def readme_example(name: str) -> str:
    """The code of the ``<!-- example: name -->`` block of README.md or a page of docs/."""
    return example_block(name)[0]


def run_example(name: str, replace: dict[str, str] | None = None) -> None:
    """Execute the example ``name`` (each ``replace`` key swapped for its value first), its
    tracebacks naming the page."""
    code, page = example_block(name)
    for old, new in (replace or {}).items():
        assert old in code, f"the example {name!r} lost {old!r}"
        code = code.replace(old, new)
    exec(compile(code, str(page.relative_to(ROOT)), "exec"), {"__name__": f"example_{name}"})


def test_readme_example_runs(capsys):
    run_example("readme")
    before, after = (float(x) for x in capsys.readouterr().out.split(" -> "))
    assert math.isfinite(before) and math.isfinite(after)
    assert before <= 0 and after <= 0  # the point's reward is minus its distance to the goal


@pytest.mark.slow
def test_research_example_runs(capsys):
    run_example("research")
    printed = capsys.readouterr().out.split("\n")
    assert printed[0] == "(3,)"
    assert printed[1] == "(10, 8, 10, 2)"  # 10 tasks per iteration
