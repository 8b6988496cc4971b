"""The install: every imported distribution is declared and bounded, the constraint files sit inside
those bounds, only the library is packaged, and the version has one source."""

from __future__ import annotations

import ast
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
import setuptools
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

import mwcnp_jax

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]
FIRST_PARTY = {"mwcnp_jax", "experiments", "benchmarks", "tests", "walker_helpers"}


def requirements(names: list[str]) -> dict[str, Requirement]:
    reqs = [Requirement(r) for r in names]
    return {canonicalize_name(r.name): r for r in reqs}


RUNTIME = requirements(PROJECT["dependencies"])
EXTRAS = {name: requirements(reqs) for name, reqs in PROJECT["optional-dependencies"].items()}


def imported_modules(folder: Path) -> set[str]:
    """Top-level names of every absolute import in the folder's Python files."""
    names = set()
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - FIRST_PARTY - {"__future__"}


def undeclared(modules: set[str], declared: set[str]) -> list[str]:
    """Modules no declared distribution provides (a module may ship in several, as mujoco)."""
    owners = metadata.packages_distributions()
    return sorted(
        m for m in modules if m in owners and not {canonicalize_name(d) for d in owners[m]} & declared
    )


def test_every_library_import_is_a_bounded_runtime_dependency():
    modules = imported_modules(ROOT / "mwcnp_jax") | imported_modules(ROOT / "experiments")
    optional = {"brax"}  # the brax face (envs/walker/brax_env.py) is the `brax` extra
    missing = undeclared(modules - optional, set(RUNTIME))
    assert not missing, f"imported but not in [project] dependencies: {missing}"
    assert "brax" in EXTRAS["brax"]
    for name, req in {**RUNTIME, **EXTRAS["dev"], **EXTRAS["brax"]}.items():
        bounds = {spec.operator for spec in req.specifier}
        assert ">=" in bounds and "<" in bounds, f"{name}: needs a lower and an upper bound, got {req}"


def test_test_imports_are_declared_in_the_dev_extra():
    modules = imported_modules(ROOT / "tests") | imported_modules(ROOT / "benchmarks")
    declared = set(RUNTIME) | set(EXTRAS["dev"]) | {"packaging", "setuptools"}  # pytest's and pip's
    missing = undeclared(modules, declared)
    assert not missing, f"imported by tests/benchmarks but not declared: {missing}"


def pins(path: Path) -> dict[str, str]:
    lines = [line.split("#")[0].strip() for line in path.read_text().splitlines()]
    return {canonicalize_name(n): v for n, v in (line.split("==") for line in lines if line)}


@pytest.mark.parametrize("name", ["constraints.txt", "constraints-gpu.txt"])
def test_constraint_pins_lie_within_the_declared_bounds(name):
    pinned = pins(ROOT / name)
    declared = {**RUNTIME, **EXTRAS["dev"], **EXTRAS["gpu"]}
    for dist in ("jax", "flax", "optax", "numpy", "mujoco", "mujoco-mjx", "tyro"):
        assert dist in pinned, f"{name} pins no {dist}"
    outside = {d: v for d, v in pinned.items() if d in declared and v not in declared[d].specifier}
    assert not outside, f"{name}: pins outside pyproject.toml's bounds: {outside}"


def test_the_gpu_extra_matches_the_cuda_plugin_of_the_gpu_runs():
    plugin = next(d for d in pins(ROOT / "constraints-gpu.txt") if d.startswith("jax-cuda"))
    cuda = plugin.removeprefix("jax-").removesuffix("-plugin")  # "cuda13"
    assert EXTRAS["gpu"]["jax"].extras == {cuda}


def test_only_the_library_is_packaged():
    found = setuptools.find_packages(ROOT, **PYPROJECT["tool"]["setuptools"]["packages"]["find"])
    assert "mwcnp_jax" in found and "mwcnp_jax.envs" in found
    assert not [p for p in found if not p.startswith("mwcnp_jax")], found


def test_version_has_one_source():
    assert "version" in PROJECT["dynamic"] and "version" not in PROJECT
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "mwcnp_jax.__version__"}
    assert mwcnp_jax.__version__.count(".") == 2


def test_importing_the_walker_prints_nothing_and_leaves_brax_out():
    """MJX's notice about a missing warp-lang does not reach a user's console, and the library
    and its Walker import brax only where the brax face is asked for."""
    import subprocess

    code = "import sys, mwcnp_jax, mwcnp_jax.envs.walker.env; sys.exit('brax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, "importing the Walker imported brax" if out.returncode == 1 else out.stderr
    assert out.stdout == ""
