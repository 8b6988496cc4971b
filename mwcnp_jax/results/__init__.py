"""Results in the paper's format, from the evaluation's returns.

* :mod:`~mwcnp_jax.results.stats`: the statistics (numpy and scipy only).
* :mod:`~mwcnp_jax.results.record`: the ``results.json`` record and the paired differences.
* :mod:`~mwcnp_jax.results.migrate`: records and run configs written by earlier versions,
  upgraded to the current shape where they are read.
* :mod:`~mwcnp_jax.results.tables`: the Markdown of ``results.md``.
* :mod:`~mwcnp_jax.results.figures`: the figures (matplotlib, imported when one is drawn).
"""
