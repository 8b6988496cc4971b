"""How far meta-training moved the policy, read from ``logs/meta_train.jsonl``: the convergence
summary of ``results.json`` and its lines in ``results.md``.

The per-iteration rows of the log (``{iteration, seed, ...}``) may carry, per policy group
(``layer_0``, ``layer_1``, ..., ``log_std``; :mod:`mwcnp_jax.diagnostics`):
``moved_rms/<group>`` and ``moved_max/<group>`` (RMS and max of ``|theta - theta_0|`` over the
group's coordinates), ``offset_cos_meta_update/<group>`` (the cosine of ``e`` with
``theta - theta_0``), and the scalars ``summed_lr`` (the sum of the outer learning rates of every
outer step so far: the most an Adam step lets any coordinate move), ``outer_lr``,
``clip_fraction/epoch_<k>`` and ``approx_kl/epoch_<k>``. :func:`convergence_summary` keeps those of
each seed's last row; rows without them (runs logged before they existed) give no entry.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

MOVED = ("moved_rms", "moved_max")
PER_EPOCH = ("clip_fraction", "approx_kl")
OFFSET_COS = "offset_cos_meta_update"


def read_meta_train_log(run: Path) -> tuple[list[dict], list[dict]]:
    """A run folder's meta-training log -> (per-iteration rows ``{iteration, seed, ...}``, chunk
    rows ``{chunk, ...}``), from ``logs/meta_train.jsonl``, or from ``logs/learning_curve.jsonl``
    where only that reduced copy is kept. FileNotFoundError when the run has neither."""
    logs = run / "logs"
    path = (
        logs / "meta_train.jsonl" if (logs / "meta_train.jsonl").exists() else logs / "learning_curve.jsonl"
    )
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if "iteration" in r], [r for r in rows if "chunk" in r]


def last_rows(history: Sequence[dict]) -> dict[int, dict]:
    """Each seed's per-iteration row with the highest ``iteration`` -> ``{seed: row}`` in seed order."""
    last: dict[int, dict] = {}
    for row in history:
        if "iteration" in row and "seed" in row:
            seed = int(row["seed"])
            if seed not in last or row["iteration"] >= last[seed]["iteration"]:
                last[seed] = row
    return dict(sorted(last.items()))


def _prefixed(row: dict, quantity: str) -> dict[str, float]:
    """``{suffix: value}`` of the keys ``quantity/<suffix>`` of ``row``, in the row's order."""
    return {k.split("/", 1)[1]: float(v) for k, v in row.items() if k.startswith(quantity + "/")}


def convergence_summary(history: Sequence[dict] | None) -> dict | None:
    """The last logged row of every seed, reduced to the convergence quantities
    -> ``{seed (str): {iteration, moved_rms, moved_max, summed_lr, outer_lr, clip_fraction, approx_kl, offset_cos}}``
    (``moved_rms``, ``moved_max`` and ``offset_cos``: ``{group: v}``; ``clip_fraction``:
    ``{epoch_k: v}``), an absent quantity ``None`` (``{}`` for the groups); ``None`` when no row
    carries ``summed_lr`` or an offset cosine."""
    summary = {}
    for seed, row in last_rows(history or []).items():
        entry = {
            "iteration": int(row["iteration"]),
            **{q: _prefixed(row, q) for q in MOVED},
            "summed_lr": None if row.get("summed_lr") is None else float(row["summed_lr"]),
            "outer_lr": None if row.get("outer_lr") is None else float(row["outer_lr"]),
            **{q: _prefixed(row, q) for q in PER_EPOCH},
            "offset_cos": _prefixed(row, OFFSET_COS),
        }
        if entry["summed_lr"] is not None or entry["offset_cos"]:
            summary[str(seed)] = entry
    return summary or None


def convergence_lines(summary: dict | None, offset_minus_pre: Sequence[str] = ()) -> list[str]:
    """The ``results.md`` lines of a :func:`convergence_summary`, each preceded by a blank line:
    the distance moved beside the summed learning rate (when logged), and ``offset_minus_pre``
    (formatted ``OFFSET - PRE`` differences) beside the offset's cosines (when logged)."""
    if not summary:
        return []
    lines = []
    moved = {seed: e for seed, e in summary.items() if e["summed_lr"] is not None and e["moved_rms"]}
    if moved:
        parts = []
        for seed, e in moved.items():
            groups = ", ".join(
                f"{g} {rms:.3g} / {e['moved_max'].get(g, float('nan')):.3g}"
                for g, rms in e["moved_rms"].items()
            )
            text = f"seed {seed} (iteration {e['iteration']}): {groups}; summed lr {e['summed_lr']:.3g}"
            epochs = [
                f"{epoch} clipped {e['clip_fraction'][epoch]:.2f}, KL {e['approx_kl'].get(epoch, float('nan')):.2g}"
                for epoch in e["clip_fraction"]
            ]
            parts.append(text + (f" ({'; '.join(epochs)})" if epochs else ""))
        lines += [
            "",
            "Convergence (logs/meta_train.jsonl, each seed's last row; RMS / max of |theta - theta_0| "
            "per policy group, beside the summed outer learning rate, the most an Adam step lets a "
            "coordinate move): " + "; ".join(parts),
        ]
    cosines = {seed: e for seed, e in summary.items() if e["offset_cos"]}
    if cosines:
        cos_text = "; ".join(
            f"seed {seed} " + ", ".join(f"{g} {c:.2f}" for g, c in e["offset_cos"].items())
            for seed, e in cosines.items()
        )
        head = "; ".join(offset_minus_pre)
        lines += [
            "",
            f"Offset: {head + '; ' if head else ''}cos(e, theta - theta_0) at each seed's last logged "
            f"iteration: {cos_text}",
        ]
    return lines
