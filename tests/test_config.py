"""The typed experiment config: presets are data, validation happens at construction, and what
``config.json`` records."""

import dataclasses

import pytest

from experiments import cartpole, point, walker
from mwcnp_jax.config import ExperimentConfig, Stage
from mwcnp_jax.pipeline import config_record


@pytest.mark.parametrize("experiment", [point, cartpole, walker], ids=lambda m: m.__name__)
def test_presets_are_experiment_configs(experiment):
    for name, cfg in experiment.PRESETS.items():
        assert isinstance(cfg, ExperimentConfig), name
        assert cfg.spec is experiment.SPEC, name


def test_config_record_leaves_out_where_it_writes_and_the_spec():
    record = config_record(point.PRESETS["quick"])
    assert not {"out", "overwrite", "spec"} & set(record)
    assert {"seed", "seeds", "env", "norml", "cnp", "eval"} <= set(record)
    assert record["norml"]["n_iterations"] == 200 and record["env"]["name"] == "point"


@pytest.mark.parametrize(
    "change, message",
    [
        ({"seeds": 0}, "seeds must be positive"),
        ({"meta_chunk_iterations": 7}, "not a multiple of meta_chunk_iterations"),
        ({"cnp": dataclasses.replace(point.PAPER.cnp, max_context=10**4)}, "exceeds the 500 transitions"),
        ({"cnp": dataclasses.replace(point.PAPER.cnp, rollout_steps=11)}, "exceeds the horizon 10"),
    ],
)
def test_config_is_validated_when_made(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(point.PAPER, **change)


def test_stages_draw_distinct_keys_and_keep_distinct_files():
    assert sorted(Stage) == [Stage.META_TRAIN, Stage.CNP_TRAIN, Stage.EVALUATE]
    assert len(set(map(int, Stage))) == len(Stage)
    for names in ([s.label for s in Stage], [s.checkpoint for s in Stage], [s.log for s in Stage]):
        assert len(set(names)) == len(Stage)
