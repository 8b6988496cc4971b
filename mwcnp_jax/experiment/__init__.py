"""The experiment protocol, stage by stage, resumable: meta-train -> dataset -> CNP -> evaluate.

The modules, from the bottom up (each imports only those above it in this list):

- :mod:`~mwcnp_jax.experiment.stages`: the table of stages (PRNG stream, checkpoint, log, chunk
  count) and the run folder's layout.
- :mod:`~mwcnp_jax.experiment.state`: the stages' initial states, seed keys, finished checkpoints.
- :mod:`~mwcnp_jax.experiment.status`: how a run ends (:class:`RunStatus`, :class:`RunResult`).
- :mod:`~mwcnp_jax.experiment.record`: the config record (``config.json``) and run identities.
- :mod:`~mwcnp_jax.experiment.chunks`: the chunk loop with its callbacks, and stage checkpoints.
- :mod:`~mwcnp_jax.experiment.meta_train`, :mod:`~mwcnp_jax.experiment.cnp_train`: the
  training stages, each callable without a run folder (``meta_train``, ``train_cnp``) and in one
  (``meta_train_stage``, ``cnp_stage``).
- :mod:`~mwcnp_jax.experiment.batch_sizing`, :mod:`~mwcnp_jax.experiment.store`,
  :mod:`~mwcnp_jax.experiment.evaluate`: the evaluation, its batch sizes and its batch store.
- :mod:`~mwcnp_jax.experiment.trained`: a finished run's models, for an evaluation-only run.
- :mod:`~mwcnp_jax.experiment.folder`: the run folder claimed and checked before the stages.
- :mod:`~mwcnp_jax.experiment.run`: :func:`~mwcnp_jax.experiment.run.run_experiment`.

This package module imports none of them (``mwcnp_jax.config`` imports the stage table), so
import the one you need: ``from mwcnp_jax.experiment.run import run_experiment``.
"""
