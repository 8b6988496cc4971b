import json

import numpy as np
import pytest
from flax import serialization

from mwcnp_jax.checkpoint import load_checkpoint, save_checkpoint
from mwcnp_jax.data import DatasetError, DatasetWriter, load_dataset
from mwcnp_jax.io import FileFormatError


def _shard(n=3, r=4, t=5, obs_dim=2, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        obs=rng.normal(size=(n, r, t, obs_dim)).astype(np.float32),
        action=rng.normal(size=(n, r, t, act_dim)).astype(np.float32),
        next_obs=rng.normal(size=(n, r, t, obs_dim)).astype(np.float32),
        mask=rng.random((n, r, t)) > 0.2,
        done=rng.random((n, r, t)) > 0.9,
        task_id=np.arange(n, dtype=np.int32),
        iteration=np.zeros(n, np.int32),
        task_descriptor=rng.normal(size=n).astype(np.float32),
    )


def _writer(root):
    return DatasetWriter(root, env_name="point", obs_dim=2, act_dim=2, horizon=5, rollouts_per_batch=4, seed=0)


@pytest.fixture
def dataset_dir(tmp_path):
    writer = _writer(tmp_path / "ds")
    shards = [_shard(seed=0), _shard(n=2, seed=1)]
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


def test_resume_truncates_unlisted_shards(dataset_dir):
    root, _ = dataset_dir
    writer = _writer(root)
    writer.truncate(1)
    assert load_dataset(root).n_batches == 3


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
