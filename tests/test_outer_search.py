"""The outer-update search's summary and the side-by-side learning curves, on hand-written logs."""

import json

import pytest

from experiments import learning_curves, outer_search
from mwcnp_jax.convergence import read_meta_train_log


def _write_run(folder, returns_per_seed, chunk_iterations=2, real_steps=40):
    (folder / "logs").mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"meta_chunk_iterations": chunk_iterations}))
    rows = [
        {"iteration": i, "seed": seed, "post_update_return": value}
        for seed, values in enumerate(returns_per_seed)
        for i, value in enumerate(values)
    ]
    rows.append({"chunk": 0, "real_steps": real_steps})
    (folder / "logs" / "meta_train.jsonl").write_text("\n".join(json.dumps(r) for r in rows))


def test_the_curve_end_flags_a_return_still_rising(tmp_path):
    _write_run(tmp_path, [[float(i) for i in range(50)], [10.0] * 50])
    ends = outer_search.learning_curve_end(read_meta_train_log(tmp_path)[0])
    assert ends["0"]["rising"] and ends["0"]["end"] == pytest.approx(47.0)
    assert not ends["1"]["rising"] and ends["1"]["rise_last_fifth"] == pytest.approx(0.0, abs=1e-9)


def test_learning_curves_draw_runs_against_environment_steps(tmp_path):
    _write_run(tmp_path / "a", [[1.0, 2.0, 3.0], [2.0, 3.0, 4.0]])
    _write_run(tmp_path / "b", [[1.0, 1.0, 1.0]])
    rows, chunks = read_meta_train_log(tmp_path / "a")
    assert learning_curves.steps_per_iteration(tmp_path / "a", chunks, 2) == pytest.approx(10.0)
    iterations, values = learning_curves.curves(rows, "post_update_return")
    assert values.shape == (2, 3) and list(iterations) == [0, 1, 2]
    out = tmp_path / "curves.png"
    learning_curves.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)])
    assert out.read_bytes()[:4] == b"\x89PNG"


def test_learning_curves_refuse_a_folder_without_a_log(tmp_path):
    with pytest.raises(SystemExit, match="cannot read the meta-training log"):
        learning_curves.main([str(tmp_path), "--out", str(tmp_path / "x.png")])


def test_every_candidate_is_a_valid_command_line():
    """Each search candidate parses into a config of its experiment (no flag misspelt)."""
    from experiments.cli import parse_config

    for env, candidates in outer_search.CANDIDATES.items():
        presets = __import__(f"experiments.{env}", fromlist=["PRESETS"]).PRESETS
        for name, flags in candidates.items():
            cfg = parse_config(presets, [*outer_search.SCALES[env], *flags], prog=f"{env} {name}")
            assert cfg.env.name == env
