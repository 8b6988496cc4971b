"""The extrapolation probe of a finished run: does the meta-policy score better further along its
meta-update?

For each scale ``k`` the policy ``theta_0 + k (theta - theta_0)``, where ``theta`` is the trained
meta-policy and ``theta_0`` the parameters meta-training started from (rebuilt from the run's
training seeds by :func:`initial_policies`), is scored unadapted in real rollouts, as the
evaluation scores ``PRE`` (``k = 1`` is PRE; ``k = 0`` the initial policy). ``theta + e`` (the
``OFFSET`` policy) is scored beside them. Every policy of a training seed is scored with the same
keys on the same target tasks, so differences between scales are paired. A scale above 1 that
scores better than ``k = 1`` says the meta-update was still improving the policy when training
stopped.

Where the environment has a nominal observation (:meth:`Environment.nominal_observation`, the
cart-pole's upright state), :func:`local_gains` gives the policy's ``d mean action / d observation``
there.

Everything here is a pure function of pytrees; :func:`probe` puts it together for a loaded
:class:`mwcnp_jax.runs.Run` and :func:`probe_markdown` renders its record.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mwcnp_jax.envs.base import Environment, PyTree
from mwcnp_jax.experiment.state import initial_states
from mwcnp_jax.norml import NormlConfig, make_networks
from mwcnp_jax.report import lower_is_better, metric_values, paired_difference
from mwcnp_jax.rollout import episode_return, real_rollout
from mwcnp_jax.runs import Run, run_seeds

DEFAULT_SCALES = (1.0, 1.5, 2.0, 3.0)
OFFSET_POLICY = "theta + e"


def initial_policies(env: Environment, norml_cfg: NormlConfig, cnp_cfg, seeds: tuple[int, ...]) -> dict:
    """The meta-policy parameters ``theta_0`` that meta-training of ``seeds`` started from (leaves
    ``[seeds, ...]``): :func:`mwcnp_jax.experiment.state.initial_states`, the states meta-training starts
    from. Call it under the run's PRNG implementation (``experiments.cli.default_prng``)."""
    meta_state, _ = initial_states(env, norml_cfg, cnp_cfg, seeds)
    return meta_state.params.policy


def extrapolate(initial: PyTree, trained: PyTree, scale: float | jax.Array) -> PyTree:
    """``initial + scale * (trained - initial)`` leaf by leaf (same structure and shapes)."""
    return jax.tree_util.tree_map(lambda a, b: a + scale * (b - a), initial, trained)


def probe_policies(initial: dict, trained: dict, offset: dict, scales: Sequence[float]) -> dict:
    """One seed's probed policies stacked on a leading ``[len(scales) + 1]`` axis: the
    extrapolations for ``scales`` in order, then ``trained + offset``."""
    policies = [extrapolate(initial, trained, k) for k in scales]
    policies.append(jax.tree_util.tree_map(jnp.add, trained, offset))
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *policies)


def policy_returns(
    env: Environment,
    norml_cfg: NormlConfig,
    policies: dict,
    task_params: PyTree,
    task_indices: jax.Array,
    key: jax.Array,
    n_rollouts: int,
) -> jax.Array:
    """Mean undiscounted return of real rollouts of each policy ``[P, ...]`` in each task
    ``[tasks, ...]`` -> ``[P, tasks]``. Task ``i`` uses
    ``split(fold_in(key, task_indices[i]), n_rollouts)`` for every policy. Pure, not jitted."""
    nets = make_networks(env, norml_cfg)

    def one(policy, params, index):
        keys = jax.random.split(jax.random.fold_in(key, index), n_rollouts)
        act = nets.act_fn(policy)
        rollouts = jax.vmap(lambda k: real_rollout(env, params, act, k))(keys)
        return jnp.mean(episode_return(rollouts))

    per_task = jax.vmap(one, in_axes=(None, 0, 0))
    return jax.vmap(per_task, in_axes=(0, None, None))(policies, task_params, task_indices)


def local_gains(env: Environment, norml_cfg: NormlConfig, policy: dict, obs: jax.Array) -> jax.Array:
    """``d mean action / d observation`` of ``policy`` at ``obs [obs_dim]`` -> ``[act_dim, obs_dim]``."""
    nets = make_networks(env, norml_cfg)
    return jax.jacobian(lambda o: nets.policy.apply(policy, o)[0])(obs)


def probe_task_indices(n_targets: int, n_tasks: int) -> np.ndarray:
    """``n_tasks`` indices into the target tasks, evenly spread over them (all when fewer)."""
    if n_tasks >= n_targets:
        return np.arange(n_targets)
    return np.unique(np.round(np.linspace(0, n_targets - 1, n_tasks)).astype(int))


def policy_names(scales: Sequence[float]) -> list[str]:
    return [f"k = {k:g}" for k in scales] + [OFFSET_POLICY]


def probe(
    run: Run,
    metric: str,
    initial: dict,
    seed_indices: Sequence[int],
    scales: Sequence[float] = DEFAULT_SCALES,
    n_tasks: int = 5,
    n_rollouts: int = 10,
    key: jax.Array | None = None,
) -> dict:
    """Probe the loaded ``run`` (:class:`mwcnp_jax.runs.Run`) -> a JSON-able record.

    ``initial``: :func:`initial_policies` of all the run's seeds (leaves ``[seeds, ...]``);
    ``seed_indices``: which of the run's training seeds to probe (indices into its seed axis);
    ``metric``: the experiment's metric (a loss is minus the return). ``scales`` must differ and
    contain 1 (the comparison's reference). The record holds ``rows`` (one per policy:
    ``per_task [seeds][tasks]``, ``per_train_seed [seeds]``, ``mean``), ``versus_k1`` (per seed, every other
    policy's paired difference to ``k = 1`` over the tasks, :func:`mwcnp_jax.report.paired_difference`),
    ``stopped_short`` (the seeds where some ``k > 1`` is better than ``k = 1`` with its 95%
    interval over the tasks excluding zero) and ``gains`` (None without a nominal observation).
    """
    if 1.0 not in [float(k) for k in scales]:
        raise ValueError("the scales must include 1 (the meta-policy itself)")
    if len(set(scales)) != len(scales):
        raise ValueError(f"the scales must differ, got {' '.join(f'{k:g}' for k in scales)}")
    env, norml_cfg = run.env, run.norml
    seeds = [run_seeds(run.config)[i] for i in seed_indices]
    pick = lambda tree: jax.tree_util.tree_map(lambda x: x[np.asarray(seed_indices)], tree)
    trained, theta_0, offset = pick(run.meta_params.policy), pick(initial), pick(run.meta_params.offset)
    targets = np.asarray(env.target_task_ids)
    indices = probe_task_indices(len(targets), n_tasks)
    task_params = env.task_params(jnp.asarray(targets[indices]))
    key = jax.random.PRNGKey(0) if key is None else key

    def one_seed(initial_, trained_, offset_):
        policies = probe_policies(initial_, trained_, offset_, scales)
        return policy_returns(env, norml_cfg, policies, task_params, jnp.asarray(indices), key, n_rollouts)

    returns = np.asarray(jax.jit(jax.vmap(one_seed))(theta_0, trained, offset))  # [seeds, P, tasks]
    values = metric_values(returns, metric)
    names = policy_names(scales)
    rows = [
        {
            "policy": name,
            "scale": float(scales[p]) if p < len(scales) else None,
            "per_task": values[:, p].tolist(),
            "per_train_seed": values[:, p].mean(-1).tolist(),
            "mean": float(values[:, p].mean()),
        }
        for p, name in enumerate(names)
    ]
    reference = [float(k) for k in scales].index(1.0)
    versus = {
        str(seed): {
            name: paired_difference(values[s, p], values[s, reference], metric)
            for p, name in enumerate(names)
            if p != reference
        }
        for s, seed in enumerate(seeds)
    }
    stopped_short = [
        seed
        for seed in seeds
        if any(
            _resolved_better(versus[str(seed)][name], metric)
            for name, k in zip(names, scales, strict=False)
            if k > 1
        )
    ]
    nominal = env.nominal_observation()
    gains = None
    if nominal is not None:
        gain = jax.jit(jax.vmap(lambda p: local_gains(env, norml_cfg, p, nominal)))
        gains = {
            "observation": np.asarray(nominal).tolist(),
            "meta_policy": np.asarray(gain(trained)).tolist(),  # [seeds, act_dim, obs_dim]
            "initial": np.asarray(gain(theta_0)).tolist(),
        }
    return {
        "env": env.name,
        "metric": metric,
        "scales": [float(k) for k in scales],
        "train_seeds": seeds,
        "target_task_ids": targets[indices].tolist(),
        "n_rollouts": n_rollouts,
        "rows": rows,
        "versus_k1": versus,
        "stopped_short": stopped_short,
        "gains": gains,
    }


def _resolved_better(paired: dict, metric: str) -> bool:
    """The paired difference's 95% interval lies wholly on the better side of zero."""
    ci = paired["ci95"]
    if ci is None:
        return False
    return ci[1] < 0 if lower_is_better(metric) else ci[0] > 0


def probe_markdown(record: dict, run_label: str = "") -> str:
    """The probe record as Markdown: the table (policy x training seed, and the mean over seeds),
    every policy's paired difference to ``k = 1`` per seed, the verdict, and the local gains if any."""
    metric = record["metric"].replace("_", " ")
    seeds = record["train_seeds"]
    head = f"# Extrapolation probe{f' of {run_label}' if run_label else ''}: {metric}"
    lines = [
        head,
        "",
        f"Policies `theta_0 + k (theta - theta_0)` and `theta + e`, unadapted, on target tasks "
        f"{', '.join(map(str, record['target_task_ids']))}, {record['n_rollouts']} real rollouts each "
        f"(the same keys for every policy); {'lower' if lower_is_better(record['metric']) else 'higher'} "
        "is better. `k = 1` is PRE."
        + (f" Physics engine: {record['physics_backend']}." if record.get("physics_backend") else ""),
        "",
        "| policy | " + " | ".join(f"seed {s}" for s in seeds) + " | mean over seeds |",
        "|---|" + "---|" * (len(seeds) + 1),
    ]
    for row in record["rows"]:
        cells = " | ".join(f"{v:.2f}" for v in row["per_train_seed"])
        lines.append(f"| {row['policy']} | {cells} | {row['mean']:.2f} |")
    lines += ["", "Against `k = 1`, per seed (paired over the tasks, 95% interval; resolved ones in bold):"]
    for seed in seeds:
        parts = []
        for name, paired in record["versus_k1"][str(seed)].items():
            ci = paired["ci95"]
            text = f"{name} {paired['mean']:+.2f}" + ("" if ci is None else f" [{ci[0]:+.2f}, {ci[1]:+.2f}]")
            resolved = ci is not None and (ci[1] < 0 or ci[0] > 0)
            parts.append(f"**{text}**" if resolved else text)
        lines.append(f"- seed {seed}: " + "; ".join(parts))
    short = record["stopped_short"]
    lines += [
        "",
        (
            f"Stopped short: training seed{'s' if len(short) > 1 else ''} {', '.join(map(str, short))} "
            "(some `k > 1` scores better than `k = 1`, its interval over the tasks excluding zero): "
            "the meta-update was still improving the policy."
            if short
            else "Stopped short: no seed (no `k > 1` scores better than `k = 1` with an interval over "
            "the tasks excluding zero)."
        ),
    ]
    gains = record.get("gains")
    if gains:
        obs = ", ".join(f"{v:g}" for v in gains["observation"])
        lines += ["", f"Local gains `d mean action / d observation` at the nominal observation [{obs}]:"]
        for s, seed in enumerate(seeds):
            fmt = lambda m: "; ".join("[" + ", ".join(f"{v:+.3f}" for v in row) + "]" for row in m)
            lines.append(
                f"- seed {seed}: meta-policy {fmt(gains['meta_policy'][s])}, initial {fmt(gains['initial'][s])}"
            )
    return "\n".join(lines) + "\n"
