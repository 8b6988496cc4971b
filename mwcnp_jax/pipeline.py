"""The names :mod:`mwcnp_jax.experiment` defines, importable from here as before it was split
(see that package's modules)."""

from mwcnp_jax.experiment.batch_sizing import (
    batch_size_candidates,
    fitting_batch_size,
    smaller_batch_size,
    task_batches,
)
from mwcnp_jax.experiment.chunks import NumericalFaultError
from mwcnp_jax.experiment.cnp_train import cnp_stage
from mwcnp_jax.experiment.evaluate import batch_evaluator, batch_output_shapes, evaluate
from mwcnp_jax.experiment.folder import preflight, prepare_run_folder
from mwcnp_jax.experiment.meta_train import (
    dataset_expectations,
    diagnostics_rows,
    meta_train_stage,
    physics_backend,
)
from mwcnp_jax.experiment.record import (
    ENGINE_FIELDS,
    EVALUATION_ONLY_FIELDS,
    LOGGING_ONLY_FIELDS,
    VOLATILE_FIELDS,
    config_record,
    read_config_record,
    recorded_with_defaults,
    run_identity,
    training_differences,
)
from mwcnp_jax.experiment.run import PhysicsDivergedError, check_physics, run_experiment
from mwcnp_jax.experiment.stages import dataset_dir
from mwcnp_jax.experiment.state import initial_states
from mwcnp_jax.experiment.status import RunResult, RunStatus
from mwcnp_jax.experiment.store import EvaluationStore, batch_identity, models_digest, stored_evaluation
from mwcnp_jax.experiment.trained import load_trained
from mwcnp_jax.run_folder import RunFolderError

__all__ = [
    "ENGINE_FIELDS",
    "EVALUATION_ONLY_FIELDS",
    "LOGGING_ONLY_FIELDS",
    "VOLATILE_FIELDS",
    "EvaluationStore",
    "NumericalFaultError",
    "PhysicsDivergedError",
    "RunFolderError",
    "RunResult",
    "RunStatus",
    "batch_evaluator",
    "batch_identity",
    "batch_output_shapes",
    "batch_size_candidates",
    "check_physics",
    "cnp_stage",
    "config_record",
    "dataset_dir",
    "dataset_expectations",
    "diagnostics_rows",
    "evaluate",
    "fitting_batch_size",
    "initial_states",
    "load_trained",
    "meta_train_stage",
    "models_digest",
    "physics_backend",
    "preflight",
    "prepare_run_folder",
    "read_config_record",
    "recorded_with_defaults",
    "run_experiment",
    "run_identity",
    "smaller_batch_size",
    "stored_evaluation",
    "task_batches",
    "training_differences",
]
