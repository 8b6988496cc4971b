"""CNP training step (``CNPTrainer.step``, jitted): transitions/s against tasks per batch.

Each task in a batch has 64 context and 64 target transitions (``min_context = max_context = 64``,
``n_targets = 64``), drawn on the device from a synthetic dataset with Walker dimensions
(obs 17, act 6) and with point dimensions (obs 2, act 2). The default CNP sizes are used (encoder
3 x 128 + 128 latent, decoder 2 x 128). A transition here is one context or target tuple
(128 per task per step).

At the largest batch the library step (``CNPTrainer.step``: ``CNP.loss``, whose decoder applies
its first layers as ``x W_x + (r W_r)`` with the latent product once per task, see
``networks.ConcatDense``; float32 or ``CNPConfig(compute_dtype="bfloat16")``) is compared with
variants (same parameters, same batches, the same guarded Adam update, ``CNPTrainer.update``):

* ``matmul precision float32``: the library step traced under ``jax.default_matmul_precision``;
* ``concatenated latent``: the same loss written out here with the latent broadcast to every
  target and concatenated to its input (128 more input columns per target);
* ``packed gather``: ``CNP.loss`` on the same batch drawn from obs, action and next obs stored as
  one ``[.., 2 obs + act]`` array (2 gathers instead of 6);
* ``bf16``: matmul inputs and activations in bfloat16 (parameters, latent mean, loss and Adam in
  float32);
* ``recomputed``: ``CNP.loss`` under ``jax.checkpoint``, saving nothing (``all``) or only the
  matmul outputs (``dots``) for the backward pass, which recomputes the rest (the HBM floor
  printed beside them still counts stored activations, so it is not their floor);
* ``fused encoder (Pallas)`` (GPU only): ``CNP.loss`` with each task's latent (the encoder MLP
  and the masked mean over its context) from one Pallas kernel per block of tasks, whose
  ``custom_vjp`` backward is a Pallas kernel too, recomputing the encoder activations in the
  kernel instead of storing them (``pallas_encoder.py``; the floor printed still counts them).

    python -m benchmarks.cnp_throughput [--quick] [--out DIR]
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax

from benchmarks import common
from benchmarks.pallas_encoder import fused_latent
from mwcnp_jax.cnp import (
    CNP,
    CNPBatch,
    CNPConfig,
    CNPModel,
    CNPTrainer,
    CNPTrainState,
    fit_normalizer,
    make_cnp_optimizer,
    sample_batch,
    sample_batch_with,
    to_device_dataset,
)
from mwcnp_jax.networks import gaussian_log_prob
from mwcnp_jax.numerics import guarded_update

N_CONTEXT = N_TARGET = 64
DIMS = {"walker": (17, 6), "point": (2, 2)}
H100_HBM_BYTES_PER_S = 3.35e12
H100_FLOPS = {"fp32 (CUDA cores)": 67e12, "tf32 tensor": 495e12, "bf16 tensor": 989e12}


def synthetic(obs_dim: int, act_dim: int, n_batches: int = 512, per_batch: int = 256, seed: int = 0):
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n_batches, per_batch, obs_dim)).astype(np.float32)
    action = rng.uniform(-1, 1, (n_batches, per_batch, act_dim)).astype(np.float32)
    next_obs = (obs + 0.1 * rng.standard_normal(obs.shape)).astype(np.float32)
    mask = np.ones((n_batches, per_batch), bool)
    return fit_normalizer(obs, action, next_obs, mask), to_device_dataset(obs, action, next_obs, mask)


def cnp_config(batch_tasks: int, compute_dtype: Literal["float32", "bfloat16"] = "float32") -> CNPConfig:
    return CNPConfig(
        batch_tasks=batch_tasks,
        min_context=N_CONTEXT,
        max_context=N_CONTEXT,
        n_targets=N_TARGET,
        compute_dtype=compute_dtype,
    )


# ---------------------------------------------------------------- variants (benchmark-only)


def _mlps(tree) -> list[list[dict]]:
    """The Dense layers of each ``MLP_k`` of a flax param tree, in order."""
    params = tree["params"]
    names = sorted((k for k in params if k.startswith("MLP_")), key=lambda k: int(k.split("_")[1]))
    return [[params[n][f"Dense_{i}"] for i in range(len(params[n]))] for n in names]


def _mlp(layers, x, dtype):
    """ReLU MLP in ``dtype``."""
    for i, layer in enumerate(layers):
        x = jnp.dot(x.astype(dtype), layer["kernel"].astype(dtype)) + layer["bias"].astype(dtype)
        if i < len(layers) - 1:
            x = jax.nn.relu(x)
    return x


def concatenated_latent_loss(cnp: CNP, net, norm, batch: CNPBatch, dtype) -> jax.Array:
    """``CNP.loss`` written out with the latent broadcast to every target and concatenated to the
    decoder's inputs (decoder + termination head, as ``networks.CNPDecoder``), in ``dtype``."""
    ctx, tgt = batch.context, batch.target
    (enc,), dec = _mlps(net["encoder"]), _mlps(net["decoder"])
    x_ctx = jnp.concatenate(
        [
            (ctx.obs - norm.obs_mean) / norm.obs_std,
            (ctx.action - norm.action_mean) / norm.action_std,
            (ctx.next_obs - ctx.obs - norm.delta_mean) / norm.delta_std,
        ],
        -1,
    )
    codes = _mlp(enc, x_ctx, dtype).astype(jnp.float32)  # [B, C, latent]
    w = ctx.mask.astype(jnp.float32)[..., None]
    latent = jnp.sum(codes * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)  # [B, latent]
    x_tgt = jnp.concatenate(
        [(tgt.obs - norm.obs_mean) / norm.obs_std, (tgt.action - norm.action_mean) / norm.action_std], -1
    )
    d = cnp.obs_dim
    lat = jnp.broadcast_to(latent[:, None, :], (*x_tgt.shape[:-1], latent.shape[-1]))
    x_full = jnp.concatenate([x_tgt, lat], -1)
    out = _mlp(dec[0], x_full, dtype).astype(jnp.float32)
    mu, sigma = out[..., :d], jax.nn.softplus(out[..., d : 2 * d]) + cnp.cfg.min_sigma
    delta = (tgt.next_obs - tgt.obs - norm.delta_mean) / norm.delta_std
    count = jnp.maximum(jnp.sum(tgt.mask, -1), 1)
    task_mean = lambda x: jnp.sum(jnp.where(tgt.mask, x, 0.0), -1) / count
    loss = jnp.mean(task_mean(-gaussian_log_prob(mu, jnp.log(sigma), delta)))
    # the termination head: an MLP on [s, a, r, stop_gradient(mu)]
    mu_in = jax.lax.stop_gradient(mu)
    logit = _mlp(dec[1], jnp.concatenate([x_full, mu_in], -1), dtype)
    bce = optax.sigmoid_binary_cross_entropy(
        logit[..., 0].astype(jnp.float32), batch.target_done.astype(jnp.float32)
    )
    return loss + cnp.cfg.termination_weight * jnp.mean(task_mean(bce))


class GivenLatentCNP(CNP):
    """A ``CNP`` whose ``latent`` of a "context" is that context: its loss takes a batch whose
    context is the tasks' latents ``[tasks, latent_dim]``, computed elsewhere."""

    def latent(self, model: CNPModel, context) -> jax.Array:
        return context


def fused_encoder_loss(
    cnp: CNP, model: CNPModel, batch: CNPBatch, dtype, tasks_per_program: int = 16, interpret=None
) -> jax.Array:
    """``CNP.loss`` with the task latents from :func:`pallas_encoder.fused_latent` (matmul inputs
    in ``dtype``, ``tasks_per_program`` tasks per kernel program); the decoder, termination head
    and loss are the library's."""
    ctx, norm = batch.context, model.normalizer
    x = jnp.concatenate(
        [*cnp._inputs(norm, ctx.obs, ctx.action), cnp._standardised_delta(norm, ctx.obs, ctx.next_obs)], -1
    )
    (enc,) = _mlps(model.net["encoder"])
    latent = fused_latent(enc, x, ctx.mask, dtype, tasks_per_program, interpret)
    # the context slot carries the latents, which GivenLatentCNP.latent passes through
    given = batch._replace(context=latent)  # type: ignore[arg-type]
    return GivenLatentCNP(cnp.obs_dim, cnp.act_dim, cnp.cfg).loss(model, given)


def packed_sample_batch(key, packed, n_valid, n_rows, cfg: CNPConfig, obs_dim: int, act_dim: int):
    """``sample_batch`` with the same random draws from one packed ``[rows, M, 2 obs + act + 1]``
    array."""
    d = obs_dim

    def gather(rows, cols):
        x = packed[rows[:, None], cols]  # one gather for obs, next obs, action and done
        return x[..., :d], x[..., 2 * d : 2 * d + act_dim], x[..., d : 2 * d], x[..., -1] > 0.5

    return sample_batch_with(key, gather, n_valid, n_rows, cfg)


def pack(data) -> jax.Array:
    """``[rows, M, obs | next_obs | action | done]`` from a DeviceDataset."""
    return jnp.concatenate(
        [data.obs, data.next_obs, data.action, data.done.astype(jnp.float32)[..., None]], -1
    )


REMAT_POLICIES = {
    "all": None,  # nothing saved: the backward pass recomputes every activation
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,  # matmul outputs kept
}


def update_with(trainer: CNPTrainer, state: CNPTrainState, loss_of_net):
    """``CNPTrainer.update`` with ``loss_of_net(net) -> loss`` in place of its ``CNP.loss``."""
    loss, grads = jax.value_and_grad(loss_of_net)(state.model.net)
    net, opt_state, skipped = guarded_update(
        make_cnp_optimizer(trainer.cnp.cfg), loss, grads, state.opt_state, state.model.net
    )
    new_state = CNPTrainState(dataclasses.replace(state.model, net=net), opt_state, state.step + 1)
    return new_state, {"loss": loss, "update_skipped": skipped}


def variant_step(
    trainer: CNPTrainer,
    concatenated: bool,
    packed: bool,
    dtype=jnp.float32,
    remat: str | None = None,
    fused_encoder: bool = False,
):
    """A jitted ``(state, key, data, packed_data) -> (state, metrics)`` like ``CNPTrainer.step``:
    ``CNP.loss``, its concatenated-latent form (in ``dtype``) or, with ``fused_encoder``, its form
    with the latents from the Pallas encoder (:func:`fused_encoder_loss`), on a batch drawn by
    ``sample_batch`` or its packed form (the same draws); with ``remat`` (a key of
    ``REMAT_POLICIES``) the loss is wrapped in ``jax.checkpoint``, trading stored activations
    for recomputation in the backward pass."""
    cnp = trainer.cnp
    if concatenated and fused_encoder:
        raise ValueError("concatenated and fused_encoder are two different losses")

    def step(state: CNPTrainState, key, data, packed_data):
        if packed:
            batch = packed_sample_batch(
                key, packed_data, data.n_valid, data.obs.shape[0], cnp.cfg, cnp.obs_dim, cnp.act_dim
            )
        else:
            batch = sample_batch(key, data, cnp.cfg)
        if concatenated:
            norm = state.model.normalizer
            loss_of_net = lambda net: concatenated_latent_loss(cnp, net, norm, batch, dtype)
        elif fused_encoder:
            loss_of_net = lambda net: fused_encoder_loss(
                cnp, dataclasses.replace(state.model, net=net), batch, dtype
            )
        else:
            loss_of_net = lambda net: cnp.loss(dataclasses.replace(state.model, net=net), batch)
        if remat is not None:
            loss_of_net = jax.checkpoint(loss_of_net, policy=REMAT_POLICIES[remat])
        return update_with(trainer, state, loss_of_net)

    return jax.jit(step)


# ---------------------------------------------------------------- floors


def net_shapes(obs_dim: int, act_dim: int, cfg: CNPConfig) -> dict:
    """``{"encoder": [[(fan_in, width), ...] per MLP], "decoder": ...}`` of the library's CNP."""
    normalizer, _ = synthetic(obs_dim, act_dim, n_batches=1, per_batch=2)
    shapes = jax.eval_shape(lambda: CNP(obs_dim, act_dim, cfg).init(jax.random.PRNGKey(0), normalizer))
    return {
        part: [[layer["kernel"].shape for layer in mlp] for mlp in _mlps(shapes.net[part])]
        for part in ("encoder", "decoder")
    }


def traffic_and_flops(
    batch_tasks: int,
    obs_dim: int,
    act_dim: int,
    cfg: CNPConfig,
    split: bool = False,
    bytes_per_activation: int = 4,
) -> dict:
    """A memory-traffic floor and the FLOPs of one training step (see RESULTS.md).

    Activations: every MLP's input and each layer's output, kept for the backward pass, counted
    5 times (forward: written once, read once by the next op; backward: read once; its gradient
    written once and read once); the encoder runs on ``B x 64`` context points, the decoder's
    MLPs (mean/scale and termination head) on ``B x 64`` targets, plus 3 obs_dim per target for
    the loss terms. ``split``: the decoder MLPs' inputs lose the broadcast latent (``latent_dim``
    columns) and the first layer's latent product is per task. Parameters: read in forward and
    backward, gradient written, Adam reads grad, m, v, param and writes m, v, param (10 passes,
    float32). Batch gather: the gathered rows read from the dataset and the batch written
    (2 passes, float32). FLOPs: 2 per multiply-add, forward + backward = 3 x forward.
    """
    nc, nt = batch_tasks * N_CONTEXT, batch_tasks * N_TARGET
    shapes = net_shapes(obs_dim, act_dim, cfg)
    act_el, params, fwd = 0, 0, 0
    for part, n in (("encoder", nc), ("decoder", nt)):
        for mlp in shapes[part]:
            fan_in = mlp[0][0] - (cfg.latent_dim if split and part == "decoder" else 0)
            act_el += n * (fan_in + sum(w for _, w in mlp))
            for k_in, w in mlp:
                params += k_in * w + w
                fwd += 2 * n * k_in * w
            if split and part == "decoder":
                fwd -= 2 * (n - batch_tasks) * cfg.latent_dim * mlp[0][1]
    act_el += nt * 3 * obs_dim
    act_bytes = 5 * act_el * bytes_per_activation
    param_bytes = 10 * params * 4
    gather_bytes = 2 * (nc + nt) * (2 * obs_dim + act_dim) * 4
    total = act_bytes + param_bytes + gather_bytes
    flops = 3 * fwd
    return {
        "activation_elements": act_el,
        "activation_bytes": act_bytes,
        "parameters": params,
        "parameter_bytes": param_bytes,
        "gather_bytes": gather_bytes,
        "total_bytes": total,
        "hbm_floor_s_h100": total / H100_HBM_BYTES_PER_S,
        "flops": flops,
        "flop_floor_s_h100": {k: flops / v for k, v in H100_FLOPS.items()},
    }


# ---------------------------------------------------------------- the benchmark


def time_library(obs_dim, act_dim, batch_tasks, repeats, precision=None, compute_dtype="float32"):
    """Time the library's jitted step. With a ``precision`` or a non-float32 ``compute_dtype`` it
    records ``|loss - float32 library loss|`` on one batch (the plain step is that library)."""
    normalizer, data = synthetic(obs_dim, act_dim)
    trainer = CNPTrainer(CNP(obs_dim, act_dim, cnp_config(batch_tasks, compute_dtype)))
    jitted = jax.jit(trainer.step)
    if precision is None:
        step = jitted
    else:

        def step(state, key, data):
            with jax.default_matmul_precision(precision):
                return jitted(state, key, data)

    state0 = trainer.init(jax.random.PRNGKey(0), normalizer)
    diff = None
    if precision is not None or compute_dtype != "float32":
        f32_trainer = CNPTrainer(CNP(obs_dim, act_dim, cnp_config(batch_tasks)))
        _, m_ref = jax.jit(f32_trainer.step)(state0, jax.random.PRNGKey(123), data)
        _, m_own = step(state0, jax.random.PRNGKey(123), data)
        diff = abs(float(m_ref["loss"]) - float(m_own["loss"]))
    holder = {"state": state0, "i": 0}

    def once():
        holder["i"] += 1
        holder["state"], metrics = step(holder["state"], jax.random.PRNGKey(holder["i"]), data)
        return holder["state"], metrics

    t = common.time_call(once, repeats, warmup=2)
    if diff is not None:
        t["loss_abs_diff_vs_library"] = diff
    return t


def time_variant(
    obs_dim,
    act_dim,
    batch_tasks,
    repeats,
    concatenated,
    packed,
    compute_dtype="float32",
    remat=None,
    fused_encoder=False,
):
    """Time :func:`variant_step`; records ``|loss - float32 library loss|`` on one shared batch."""
    normalizer, data = synthetic(obs_dim, act_dim)
    trainer = CNPTrainer(CNP(obs_dim, act_dim, cnp_config(batch_tasks, compute_dtype)))
    packed_data = pack(data) if packed else None
    step = variant_step(trainer, concatenated, packed, jnp.dtype(compute_dtype), remat, fused_encoder)
    state0 = trainer.init(jax.random.PRNGKey(0), normalizer)
    f32_trainer = CNPTrainer(CNP(obs_dim, act_dim, cnp_config(batch_tasks)))
    _, m_lib = jax.jit(f32_trainer.step)(state0, jax.random.PRNGKey(123), data)
    _, m_var = step(state0, jax.random.PRNGKey(123), data, packed_data)
    diff = abs(float(m_lib["loss"]) - float(m_var["loss"]))
    holder = {"state": state0, "i": 0}

    def once():
        holder["i"] += 1
        holder["state"], metrics = step(holder["state"], jax.random.PRNGKey(holder["i"]), data, packed_data)
        return holder["state"], metrics

    t = common.time_call(once, repeats, warmup=2)
    t["loss_abs_diff_vs_library"] = diff
    return t


def run(quick: bool = False, out=common.DEFAULT_OUT) -> dict:
    gpu = common.on_gpu()
    sizes = [64] if quick else [64, 256, 1024, 4096]
    repeats = 3 if quick else (20 if gpu else 5)
    record: dict = {
        "n_context": N_CONTEXT,
        "n_targets": N_TARGET,
        "cnp_config": dataclasses.asdict(CNPConfig()),
        "default_matmul_precision": str(jax.config.values["jax_default_matmul_precision"]),
        "sweep": [],
    }
    rows = []
    for env_name, (obs_dim, act_dim) in DIMS.items():
        for b in sizes:
            reps = repeats if (gpu or b <= 1024) else 3
            t = time_library(obs_dim, act_dim, b, reps)
            rate = b * (N_CONTEXT + N_TARGET) / t["median_s"]
            floor = traffic_and_flops(b, obs_dim, act_dim, cnp_config(b), split=True)
            record["sweep"].append(
                {
                    "dims": env_name,
                    "obs_dim": obs_dim,
                    "act_dim": act_dim,
                    "batch_tasks": b,
                    "timing": t,
                    "transitions_per_s": rate,
                    "floor": floor,
                }
            )
            rows.append(
                [
                    env_name,
                    b,
                    common.fmt_s(t["median_s"]),
                    common.fmt_rate(rate),
                    common.fmt_s(floor["hbm_floor_s_h100"]),
                ]
            )
    record["sweep_table"] = common.print_table(
        f"CNP training step, {N_CONTEXT} context + {N_TARGET} targets per task "
        f"({common.hardware()['label']})",
        ["dims", "tasks per batch", "median / step", "transitions/s", "H100 HBM floor (f32)"],
        rows,
    )

    # variants at the largest (GPU) or a moderate (CPU) batch, Walker dims
    b = sizes[-1] if gpu else (64 if quick else 256)
    obs_dim, act_dim = DIMS["walker"]
    reps = 3 if quick else (20 if gpu else 3)
    variants = [
        ("library CNPTrainer.step (split, f32)", lambda: time_library(obs_dim, act_dim, b, reps), True, 4),
        (
            "library, compute_dtype=bfloat16",
            lambda: time_library(obs_dim, act_dim, b, reps, compute_dtype="bfloat16"),
            True,
            2,
        ),
        (
            "library, matmul precision float32",
            lambda: time_library(obs_dim, act_dim, b, reps, "float32"),
            True,
            4,
        ),
        ("concatenated latent (f32)", lambda: time_variant(obs_dim, act_dim, b, reps, True, False), False, 4),
        (
            "library loss, packed gather (f32)",
            lambda: time_variant(obs_dim, act_dim, b, reps, False, True),
            True,
            4,
        ),
        (
            "concatenated latent, bf16",
            lambda: time_variant(obs_dim, act_dim, b, reps, True, False, "bfloat16"),
            False,
            2,
        ),
        (
            "library loss, packed gather, bf16",
            lambda: time_variant(obs_dim, act_dim, b, reps, False, True, "bfloat16"),
            True,
            2,
        ),
        *(
            (
                f"library loss, recomputed ({policy}), {name}",
                lambda policy=policy, dtype=dtype: time_variant(
                    obs_dim, act_dim, b, reps, False, False, dtype, remat=policy
                ),
                True,
                nbytes,
            )
            for policy in REMAT_POLICIES
            for name, dtype, nbytes in (("f32", "float32", 4), ("bf16", "bfloat16", 2))
        ),
        *(
            (
                f"library loss, fused encoder (Pallas), {name}",
                lambda dtype=dtype: time_variant(
                    obs_dim, act_dim, b, reps, False, False, dtype, fused_encoder=True
                ),
                True,
                nbytes,
            )
            # interpreted off a GPU: far too slow to time; f32 does not compile with Triton on an
            # H100 (393 KB of shared memory asked, 227 KB there), bf16 does
            for name, dtype, nbytes in ((("bf16", "bfloat16", 2),) if gpu else ())
        ),
    ]
    if not gpu:  # bf16 matmuls are emulated on this CPU: not informative, and slow
        variants = [v for v in variants if "bf16" not in v[0] and "bfloat16" not in v[0]]
    if quick:  # a smoke run: the library and one variant
        variants = variants[:1] + variants[3:4]
    results, rows = [], []
    for label, fn, split, nbytes in variants:
        t = fn()
        floor = traffic_and_flops(
            b, obs_dim, act_dim, cnp_config(b), split=split, bytes_per_activation=nbytes
        )
        results.append({"variant": label, "timing": t, "floor": floor})
        base = results[0]["timing"]["median_s"]
        rows.append(
            [
                label,
                common.fmt_s(t["median_s"]),
                f"{base / t['median_s']:.2f}x",
                common.fmt_s(floor["hbm_floor_s_h100"]),
                f"{t['loss_abs_diff_vs_library']:.1e}" if "loss_abs_diff_vs_library" in t else "-",
            ]
        )
    record["variants"] = {"batch_tasks": b, "dims": "walker", "results": results}
    record["variants_table"] = common.print_table(
        f"CNP step variants, Walker dims, {b} tasks x ({N_CONTEXT} + {N_TARGET})",
        ["variant", "median / step", "speed-up", "H100 HBM floor", "loss diff vs library"],
        rows,
    )
    common.write_record(out, "cnp_throughput", record, quick)
    return record


if __name__ == "__main__":
    common.main(run, __doc__.splitlines()[0])
