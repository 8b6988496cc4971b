"""The documentation's links resolve, and the README stays a front door."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote

import pytest
from test_readme_example import PAGES as EXAMPLE_PAGES

ROOT = Path(__file__).parents[1]
PAGES = (
    ROOT / "README.md",
    *sorted((ROOT / "docs").glob("*.md")),
    ROOT / "results" / "README.md",
    ROOT / "benchmarks" / "RESULTS.md",
)
LINK = re.compile(r"!?\[((?:[^\[\]]|\[[^\]]*\])*)\]\(([^)\s]+)\)")  # [text](target), one level of [] inside
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: its text lowercased, links reduced to their text,
    punctuation but ``-`` and ``_`` dropped, spaces as ``-``."""
    text = LINK.sub(lambda m: m.group(1), heading)
    return re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """The anchors of ``page``'s headings (a repeated one numbered ``-1``, ``-2``, ... as GitHub does)."""
    seen: dict[str, int] = {}
    found = set()
    for heading in re.findall(r"^#{1,6} (.*)$", FENCE.sub("", page.read_text()), re.M):
        base = slug(heading)
        count = seen.get(base, 0)
        seen[base] = count + 1
        found.add(base if count == 0 else f"{base}-{count}")
    return found


def broken_links(page: Path) -> list[str]:
    """``page``'s relative links whose file or heading does not exist."""
    broken = []
    for match in LINK.finditer(FENCE.sub("", page.read_text())):
        target = match.group(2)
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / unquote(path)).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(f"{target}: no such heading in {dest.relative_to(ROOT)}")
    return broken


def test_slug_is_githubs():
    assert slug("The test protocol (`--eval.*`)") == "the-test-protocol---eval"
    assert slug("Runs ([outer_update_gpu/](outer_update_gpu/))") == "runs-outer_update_gpu"


def test_every_relative_link_resolves():
    broken = {page.relative_to(ROOT).as_posix(): broken_links(page) for page in PAGES}
    assert not {page: links for page, links in broken.items() if links}


def test_readme_is_a_front_door():
    assert len((ROOT / "README.md").read_bytes()) <= 6 * 1024


EXAMPLES = [
    (page, match.group(1), match.group(2))
    for page in EXAMPLE_PAGES
    for match in re.finditer(r"<!-- example: (\S+) -->\s*```python\n(.*?)```", page.read_text(), re.S)
]


@pytest.mark.parametrize(("page", "name", "code"), EXAMPLES, ids=[name for _, name, _ in EXAMPLES])
def test_example_is_lint_and_format_clean(page, name, code):
    """Each example passes the project's ruff lint and format settings, as a file of its own."""
    for command in (["check", "--quiet"], ["format", "--check", "--quiet"]):
        result = subprocess.run(
            [sys.executable, "-m", "ruff", *command, "--stdin-filename", f"docs/{name}.py", "-"],
            input=code,
            capture_output=True,
            text=True,
            cwd=ROOT,
        )
        assert result.returncode == 0, f"{page.name}, example {name}: {result.stdout}{result.stderr}"
