"""The base class of every error mwcnp_jax raises on purpose.

Each module keeps its own error class (``FileFormatError`` in :mod:`mwcnp_jax.io`,
``RunFolderError`` in :mod:`mwcnp_jax.run_folder`, ...); all of them derive from
:class:`MwcnpError`, and from the built-in class they have always derived from (``ValueError``,
``RuntimeError``), so ``except MwcnpError`` catches what the library refuses and nothing else.
Their messages are one line that names the file, the field or the setting at fault.
"""

from __future__ import annotations


class MwcnpError(Exception):
    """A refusal or failure of mwcnp_jax, stated in one line."""


class ConfigError(MwcnpError, ValueError):
    """A config field holds a value that no run can use; the message names the field."""


class PrecisionError(MwcnpError, RuntimeError):
    """JAX is set to a numerical precision that mwcnp_jax does not run in (``JAX_ENABLE_X64``)."""
