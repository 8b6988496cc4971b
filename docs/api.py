"""Build the API reference of mwcnp_jax (HTML, from the docstrings) with pdoc.

    python docs/api.py [OUT]      # default OUT: /tmp/mwcnp-api; open OUT/index.html

Every module of the package gets a page, the top-level namespace (``mwcnp_jax``) first. The
package of this checkout is documented, whichever one is installed. Needs neither a GPU nor the
network.
"""

from __future__ import annotations

import pkgutil
import sys
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's mwcnp_jax, before an installed one

import pdoc  # noqa: E402
import pdoc.extract  # noqa: E402
import pdoc.render  # noqa: E402

import mwcnp_jax  # noqa: E402


def modules() -> list[str]:
    """The names to hand pdoc so that ``mwcnp_jax`` and every public module below it (no part of
    its name private) get one page each: pdoc walks a listed package's submodules itself unless
    the package's ``__all__`` leaves them out, so those it reaches are not listed again."""
    below = pkgutil.walk_packages(mwcnp_jax.__path__, "mwcnp_jax.")
    public = (m.name for m in below if not any(part.startswith("_") for part in m.name.split(".")))
    listed: list[str] = []
    reached: set[str] = set()
    for name in ["mwcnp_jax", *sorted(public)]:
        if name not in reached:
            listed.append(name)
            reached.update(pdoc.extract.walk_specs([name]))
    return listed


def main(argv: list[str]) -> None:
    if len(argv) > 1:
        sys.exit("usage: python docs/api.py [OUT]")
    out = Path(argv[0] if argv else "/tmp/mwcnp-api")
    # pdoc's own warnings (a module it cannot import, a name in __all__ that does not resolve)
    # fail the build, but for the annotations it cannot evaluate: the fields of NamedTuples and
    # dataclasses written with postponed annotations (they show as written).
    warnings.filterwarnings("error", category=UserWarning, module="pdoc")
    warnings.filterwarnings("ignore", message="Error parsing type annotation", module="pdoc")
    pdoc.render.configure(docformat="restructuredtext", footer_text=f"mwcnp_jax {mwcnp_jax.__version__}")
    pdoc.pdoc(*modules(), output_directory=out)
    print(f"API reference in {out / 'index.html'}")


if __name__ == "__main__":
    main(sys.argv[1:])
