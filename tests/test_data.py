import dataclasses
import json

import numpy as np
import pytest
from flax import serialization

from mwcnp_jax.checkpoint import load_checkpoint, save_checkpoint
from mwcnp_jax.data import DatasetError, DatasetWriter, load_dataset
from mwcnp_jax.io import FileFormatError


def _shard(n=3, r=4, t=5, obs_dim=2, act_dim=2, seed=0, iteration=0):
    rng = np.random.default_rng(seed)
    return dict(
        obs=rng.normal(size=(n, r, t, obs_dim)).astype(np.float32),
        action=rng.normal(size=(n, r, t, act_dim)).astype(np.float32),
        next_obs=rng.normal(size=(n, r, t, obs_dim)).astype(np.float32),
        mask=rng.random((n, r, t)) > 0.2,
        done=rng.random((n, r, t)) > 0.9,
        task_id=np.arange(n, dtype=np.int32),
        iteration=np.full(n, iteration, np.int32),
        task_descriptor=rng.normal(size=n).astype(np.float32),
    )


def _writer(root, **logging):
    return DatasetWriter(
        root, env_name="point", obs_dim=2, act_dim=2, horizon=5, rollouts_per_batch=4, seed=0, **logging
    )


@pytest.fixture
def dataset_dir(tmp_path):
    writer = _writer(tmp_path / "ds")
    shards = [_shard(seed=0, iteration=0), _shard(n=2, seed=1, iteration=1)]
    for shard in shards:
        writer.append(**shard)
    writer.finish()
    return tmp_path / "ds", shards


def test_round_trip(dataset_dir):
    root, shards = dataset_dir
    data = load_dataset(root, env_name="point", obs_dim=2, act_dim=2)
    assert data.n_batches == 5 and data.obs.shape == (5, 20, 2)
    np.testing.assert_array_equal(data.obs[:3], shards[0]["obs"].reshape(3, 20, 2))
    np.testing.assert_array_equal(data.mask[3:], shards[1]["mask"].reshape(2, 20))
    assert data.n_transitions == sum(int(s["mask"].sum()) for s in shards)


def test_corrupted_shard_is_refused_by_name(dataset_dir):
    root, _ = dataset_dir
    shard = root / "shard_00001.npz"
    raw = bytearray(shard.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="shard_00001.npz is corrupted"):
        load_dataset(root)


def test_truncated_shard_is_refused(dataset_dir):
    root, _ = dataset_dir
    shard = root / "shard_00000.npz"
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(DatasetError, match="shard_00000.npz is corrupted or truncated"):
        load_dataset(root)


def test_wrong_environment_or_dimensions_refused(dataset_dir):
    root, _ = dataset_dir
    with pytest.raises(DatasetError, match="env='point', expected 'cartpole'"):
        load_dataset(root, env_name="cartpole")
    with pytest.raises(DatasetError, match="obs_dim=2, expected 17"):
        load_dataset(root, obs_dim=17)


def test_writer_refuses_to_append_to_another_dataset(dataset_dir):
    root, _ = dataset_dir
    with pytest.raises(DatasetError, match="horizon=5, expected 7 .*use another output folder"):
        DatasetWriter(root, env_name="point", obs_dim=2, act_dim=2, horizon=7, rollouts_per_batch=4, seed=0)
    meta = json.loads((root / "meta.json").read_text())
    (root / "meta.json").write_text(json.dumps({**meta, "format": "something else"}))
    with pytest.raises(DatasetError, match="is not an mwcnp_jax offline dataset"):
        _writer(root)


def test_nan_and_wrong_shapes_refused_on_write(tmp_path):
    writer = _writer(tmp_path / "ds")
    bad = _shard()
    bad["next_obs"][0, 0, 0, 0] = np.nan
    with pytest.raises(DatasetError, match="next_obs holds NaN or Inf"):
        writer.append(**bad)
    with pytest.raises(DatasetError, match="obs has shape"):
        writer.append(**_shard(obs_dim=3))


def test_missing_dataset_and_garbage_metadata(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "nowhere")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "meta.json").write_text("{not json")
    with pytest.raises(FileFormatError, match="not valid JSON"):
        load_dataset(tmp_path / "junk")


def test_resume_truncates_the_shards_of_later_iterations(dataset_dir):
    root, _ = dataset_dir
    writer = _writer(root)
    writer.truncate(2)  # both shards (iterations 0 and 1) were logged before iteration 2
    assert load_dataset(root).n_batches == 5
    writer.truncate(1)
    assert load_dataset(root).n_batches == 3


@pytest.fixture
def float16_dir(tmp_path):
    writer = _writer(tmp_path / "ds16", log_every_iterations=10, storage_dtype="float16")
    shard = _shard(seed=2, iteration=9)
    shard["obs"] *= 100.0  # magnitudes where float16's step (1/16 at 64-128) shows
    writer.append(**shard)
    writer.finish()
    return tmp_path / "ds16", shard


def test_float16_round_trip_within_its_precision_which_is_recorded(float16_dir):
    root, shard = float16_dir
    meta = json.loads((root / "meta.json").read_text())
    assert meta["storage_dtype"] == "float16" and meta["log_every_iterations"] == 10
    recorded = meta["shards"][0]["max_abs_rounding_error"]
    data = load_dataset(root, storage_dtype="float16", log_every_iterations=10)
    assert data.obs.dtype == np.float32 and data.next_obs.dtype == np.float32
    for key in ("obs", "action", "next_obs"):
        original = shard[key].reshape(getattr(data, key).shape)
        error = np.abs(getattr(data, key) - original)
        assert error.max() == pytest.approx(recorded[key], rel=1e-6)
        assert np.all(error <= np.abs(original) * 2.0**-11 + 2.0**-25)  # half of float16's step
    assert recorded["obs"] > 1e-3  # the float16 rounding is real at these magnitudes
    np.testing.assert_array_equal(data.mask, shard["mask"].reshape(data.mask.shape))
    stored = np.load(root / "shard_00000.npz")
    assert stored["obs"].dtype == np.float16 and stored["mask"].dtype == bool


def test_float32_storage_is_exact(dataset_dir):
    root, _ = dataset_dir
    meta = json.loads((root / "meta.json").read_text())
    assert meta["storage_dtype"] == "float32"
    assert all(v == 0.0 for s in meta["shards"] for v in s["max_abs_rounding_error"].values())


def test_loader_and_writer_refuse_another_rate_or_precision(float16_dir):
    root, _ = float16_dir
    with pytest.raises(DatasetError, match="storage_dtype='float16', expected 'float32'"):
        load_dataset(root, storage_dtype="float32")
    with pytest.raises(DatasetError, match="log_every_iterations=10, expected 1"):
        load_dataset(root, log_every_iterations=1)
    with pytest.raises(DatasetError, match="storage_dtype='float16', expected 'float32'.*another output"):
        _writer(root, log_every_iterations=10)
    meta = json.loads((root / "meta.json").read_text())
    (root / "meta.json").write_text(json.dumps({**meta, "storage_dtype": "float32"}))
    with pytest.raises(DatasetError, match="obs is stored as float16, the dataset's metadata says float32"):
        load_dataset(root)


def test_values_beyond_float16_are_refused_and_unknown_dtypes_named(tmp_path):
    writer = _writer(tmp_path / "ds", storage_dtype="float16")
    big = _shard()
    big["next_obs"][0, 0, 0, 0] = 1e5
    with pytest.raises(DatasetError, match="next_obs holds NaN or Inf values or beyond the float16 range"):
        writer.append(**big)
    assert not list((tmp_path / "ds").glob("shard_*"))
    with pytest.raises(ValueError, match="unknown dataset storage dtype 'bfloat16'"):
        _writer(tmp_path / "other", storage_dtype="bfloat16")


def test_checkpoint_round_trip_and_corruption(tmp_path):
    tree = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "step": np.int32(4)}
    path = tmp_path / "c.ckpt"
    save_checkpoint(path, tree, {"chunks_done": 2})
    restored, meta = load_checkpoint(path, tree)
    np.testing.assert_array_equal(restored["w"], tree["w"])
    assert meta == {"chunks_done": 2}
    raw = bytearray(path.read_bytes())
    payload_at = bytes(raw).find(serialization.to_bytes(tree))
    assert payload_at > 0
    raw[payload_at + 5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match="c.ckpt is corrupted"):
        load_checkpoint(path, tree)
    path.write_bytes(b"\x00\x01")
    with pytest.raises(FileFormatError, match="truncated or corrupted|not an mwcnp_jax checkpoint"):
        load_checkpoint(path, tree)


@pytest.mark.slow
def test_meta_training_logs_every_kth_iteration_at_the_configured_precision(point_env, tiny_norml, tmp_path):
    """Logging every 4th of 8 iterations in chunks of 2 keeps exactly iterations 3 and 7, equal
    (within float16) to the same batches of a run that logs every iteration."""
    from mwcnp_jax.pipeline import meta_train_stage

    base = dataclasses.replace(tiny_norml, n_iterations=8, log_rollouts_per_phase=1)
    sparse = dataclasses.replace(base, log_every_iterations=4, log_dtype="float16")
    for name, cfg in (("all", base), ("sparse", sparse)):
        meta_train_stage(point_env, cfg, tmp_path / name, (0,), chunk_iterations=2, diagnostics_every=4)
    every = load_dataset(tmp_path / "all" / "dataset", log_every_iterations=1, storage_dtype="float32")
    kept = load_dataset(tmp_path / "sparse" / "dataset", log_every_iterations=4, storage_dtype="float16")
    meta = json.loads((tmp_path / "sparse" / "dataset" / "meta.json").read_text())
    assert [s["last_iteration"] for s in meta["shards"]] == [3, 7] and meta["complete"]
    np.testing.assert_array_equal(np.unique(kept.iteration), [3, 7])
    same = np.isin(every.iteration, [3, 7])
    np.testing.assert_array_equal(kept.task_id, every.task_id[same])
    np.testing.assert_allclose(kept.obs, every.obs[same], rtol=2.0**-11, atol=1e-7)
    np.testing.assert_array_equal(kept.mask, every.mask[same])
