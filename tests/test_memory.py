"""Work that cannot fit in memory is refused before it runs, with XLA's estimate in the message."""

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import pytest

from experiments import point
from mwcnp_jax import memory
from mwcnp_jax.memory import MemoryBudgetError, available_bytes, check_memory, host_available_bytes


def test_host_memory_is_read_from_meminfo(tmp_path):
    meminfo = tmp_path / "meminfo"
    meminfo.write_text("MemTotal:       16000000 kB\nMemAvailable:    2097152 kB\n")
    assert host_available_bytes(meminfo) == 2 * 2**30
    meminfo.write_text("MemTotal: 1 kB\n")
    assert host_available_bytes(meminfo) is None
    assert host_available_bytes(tmp_path / "missing") is None


def test_an_accelerator_offers_the_free_memory_of_its_fullest_device():
    gpu = lambda limit, used: SimpleNamespace(
        platform="gpu", memory_stats=lambda: {"bytes_limit": limit, "bytes_in_use": used}
    )
    assert available_bytes([gpu(80, 10), gpu(80, 50)]) == 30
    assert available_bytes([SimpleNamespace(platform="gpu", memory_stats=lambda: None)]) is None


def test_a_program_larger_than_the_free_memory_is_refused_with_its_estimate(monkeypatch):
    fn = jax.jit(lambda x: jnp.cumsum(x @ x.T, axis=0))
    args = (jnp.ones((512, 256)),)  # argument 0.5 MiB, output 1 MiB
    monkeypatch.setattr(memory, "host_available_bytes", lambda: 2**20)
    with pytest.raises(
        MemoryBudgetError,
        match=r"^the product needs about [0-9.]+ GiB of memory, 0\.00 GiB is free on cpu; use less$",
    ):
        check_memory(fn, args, "the product", "use less")
    monkeypatch.setattr(memory, "host_available_bytes", lambda: 2**30)
    check_memory(fn, args, "the product", "use less")  # fits


@pytest.mark.slow
def test_a_meta_iteration_that_cannot_fit_is_refused_before_it_runs(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(memory, "host_available_bytes", lambda: 2**14)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_:
        point.main(
            [
                "--preset",
                "quick",
                "--norml.n-iterations",
                "2",
                "--meta-chunk-iterations",
                "1",
                "--norml.tasks-per-iteration",
                "4",
                "--norml.rollouts-per-task",
                "2",
                "--norml.log-rollouts-per-phase",
                "2",
                "--cnp.max-context",
                "4",
                "--out",
                str(out),
            ]
        )
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_.value.code == 1 and err[-1].startswith(
        "error: a meta-train chunk (1 iterations x 4 tasks"
    ), err
    assert "GiB of memory, 0.00 GiB is free on cpu; lower norml.tasks_per_iteration" in err[-1], err
    assert not (out / "checkpoints").exists()
