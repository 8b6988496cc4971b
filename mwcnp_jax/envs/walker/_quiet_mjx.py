"""Import MJX without its import-time notice.

Without warp-lang, ``mujoco.mjx`` prints "Failed to import warp" (and "... mujoco_warp") to stdout
on every import, although only the ``warp`` backend needs it; ``WalkerEnv(backend="warp")``
refuses with its own message when warp-lang is missing. Imported first by the package.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
