"""CNP training step (``CNPTrainer.step``, jitted): transitions/s against tasks per batch.

Each task in a batch has 64 context and 64 target transitions (``min_context = max_context = 64``,
``n_targets = 64``), drawn on the device from a synthetic dataset with Walker dimensions
(obs 17, act 6) and with point dimensions (obs 2, act 2). The default CNP sizes are used (encoder
3 x 128 + 128 latent, decoder 2 x 128). A transition here is one context or target tuple
(128 per task per step).

At the largest batch the library step is compared with variants defined here (same parameters,
same batches, same Adam update; the library's ``cnp.py`` is untouched):

* ``matmul precision float32 / bfloat16``: the library step traced under
  ``jax.default_matmul_precision``;
* ``split decoder``: the decoder's first layer applied as ``x W_x + (r W_r)`` with the latent
  product computed once per task, instead of broadcasting the latent to every target and
  concatenating (the same function, 128 fewer input columns per target);
* ``packed gather``: obs, action and next obs stored as one ``[.., 2 obs + act]`` array so a batch
  is 2 gathers instead of 6;
* ``bf16``: matmul inputs and activations in bfloat16 (parameters, latent mean, loss and Adam in
  float32).

    python -m benchmarks.cnp_throughput [--quick] [--out DIR]
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import common
from mwcnp_jax.cnp import (
    CNP,
    CNPConfig,
    CNPTrainer,
    CNPTrainState,
    fit_normalizer,
    make_cnp_optimizer,
    sample_batch,
    to_device_dataset,
)
from mwcnp_jax.networks import gaussian_log_prob

import optax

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


def cnp_config(batch_tasks: int) -> CNPConfig:
    return CNPConfig(batch_tasks=batch_tasks, min_context=N_CONTEXT, max_context=N_CONTEXT,
                     n_targets=N_TARGET)


# ---------------------------------------------------------------- variants (benchmark-only)


def _layers(tree) -> list[dict]:
    mlp = tree["params"]["MLP_0"]
    return [mlp[f"Dense_{i}"] for i in range(len(mlp))]


def _mlp(layers, x, dtype, first=None):
    """ReLU MLP in ``dtype``; ``first`` replaces the first layer's ``x W + b`` when given."""
    for i, layer in enumerate(layers):
        if i == 0 and first is not None:
            x = first
        else:
            x = jnp.dot(x.astype(dtype), layer["kernel"].astype(dtype)) + layer["bias"].astype(dtype)
        if i < len(layers) - 1:
            x = jax.nn.relu(x)
    return x


def variant_loss(cnp: CNP, net, norm, batch, dtype, split: bool):
    """The library's CNP loss written out, with the decoder split and/or a compute dtype."""
    ctx, tgt = batch.context, batch.target
    enc, dec = _layers(net["encoder"]), _layers(net["decoder"])
    x_ctx = jnp.concatenate([(ctx.obs - norm.obs_mean) / norm.obs_std,
                             (ctx.action - norm.action_mean) / norm.action_std,
                             (ctx.next_obs - ctx.obs - norm.delta_mean) / norm.delta_std], -1)
    codes = _mlp(enc, x_ctx, dtype).astype(jnp.float32)  # [B, C, latent]
    w = ctx.mask.astype(jnp.float32)[..., None]
    latent = jnp.sum(codes * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1.0)  # [B, latent]
    x_tgt = jnp.concatenate([(tgt.obs - norm.obs_mean) / norm.obs_std,
                             (tgt.action - norm.action_mean) / norm.action_std], -1)
    if split:
        d = x_tgt.shape[-1]
        k0, b0 = dec[0]["kernel"].astype(dtype), dec[0]["bias"].astype(dtype)
        per_task = jnp.dot(latent.astype(dtype), k0[d:]) + b0  # [B, hidden], once per task
        first = jnp.dot(x_tgt.astype(dtype), k0[:d]) + per_task[:, None, :]
        out = _mlp(dec, None, dtype, first=first)
    else:
        lat = jnp.broadcast_to(latent[:, None, :], (*x_tgt.shape[:-1], latent.shape[-1]))
        out = _mlp(dec, jnp.concatenate([x_tgt, lat], -1), dtype)
    out = out.astype(jnp.float32)
    d = cnp.obs_dim
    mu, sigma = out[..., :d], jax.nn.softplus(out[..., d: 2 * d]) + cnp.cfg.min_sigma
    delta = (tgt.next_obs - tgt.obs - norm.delta_mean) / norm.delta_std
    count = jnp.maximum(jnp.sum(tgt.mask, -1), 1)
    task_mean = lambda x: jnp.sum(jnp.where(tgt.mask, x, 0.0), -1) / count
    loss = jnp.mean(task_mean(-gaussian_log_prob(mu, jnp.log(sigma), delta)))
    if out.shape[-1] > 2 * d:  # the termination head, when the library's decoder has one
        bce = optax.sigmoid_binary_cross_entropy(out[..., 2 * d], batch.target_done.astype(jnp.float32))
        loss = loss + getattr(cnp.cfg, "termination_weight", 1.0) * jnp.mean(task_mean(bce))
    return loss


def packed_sample_batch(key, packed, n_valid, n_rows, cfg: CNPConfig, obs_dim: int, act_dim: int):
    """``sample_batch`` with the same random draws from one packed ``[rows, M, 2 obs + act]`` array."""
    from mwcnp_jax.cnp import CNPBatch, ContextBatch

    batch_key, ctx_key, tgt_key, size_key = jax.random.split(key, 4)
    rows = jax.random.randint(batch_key, (cfg.batch_tasks,), 0, n_rows)
    nv = n_valid[rows]

    def draw(k, count):
        u = jax.random.uniform(k, (cfg.batch_tasks, count))
        cols = jnp.minimum((u * nv[:, None]).astype(jnp.int32), nv[:, None] - 1)
        x = packed[rows[:, None], cols]  # one gather for obs, next obs, action (and done)
        d = obs_dim
        return x[..., :d], x[..., 2 * d: 2 * d + act_dim], x[..., d: 2 * d], x[..., 2 * d + act_dim:]

    n_context = jax.random.randint(size_key, (cfg.batch_tasks, 1), cfg.min_context, cfg.max_context + 1)
    cmask = jnp.arange(cfg.max_context)[None, :] < n_context
    context = ContextBatch(*draw(ctx_key, cfg.max_context)[:3], cmask)
    *target, done = draw(tgt_key, cfg.n_targets)
    target = ContextBatch(*target, jnp.ones((cfg.batch_tasks, cfg.n_targets), bool))
    if "target_done" in CNPBatch._fields:
        return CNPBatch(context, target, done[..., 0] > 0.5)
    return CNPBatch(context, target)


def pack(data) -> jax.Array:
    """``[rows, M, obs | next_obs | action (| done)]`` from a DeviceDataset."""
    parts = [data.obs, data.next_obs, data.action]
    if hasattr(data, "done"):
        parts.append(data.done.astype(jnp.float32)[..., None])
    return jnp.concatenate(parts, -1)


def variant_step(cnp: CNP, dtype, split: bool, packed: bool):
    """A training step like ``CNPTrainer.step`` with the variant loss (and packed gather)."""
    cfg = cnp.cfg
    opt = make_cnp_optimizer(cfg)

    def step(state: CNPTrainState, key, data, packed_data):
        if packed:
            batch = packed_sample_batch(key, packed_data, data.n_valid, data.obs.shape[0], cfg,
                                        cnp.obs_dim, cnp.act_dim)
        else:
            batch = sample_batch(key, data, cfg)
        norm = state.model.normalizer
        loss, grads = jax.value_and_grad(
            lambda net: variant_loss(cnp, net, norm, batch, dtype, split))(state.model.net)
        finite = jnp.isfinite(loss) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)]))
        updates, opt_state = opt.update(grads, state.opt_state)
        net = optax.apply_updates(state.model.net, updates)
        keep = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, old)
        return CNPTrainState(state.model.replace(net=keep(net, state.model.net)),
                             keep(opt_state, state.opt_state), state.step + 1), {"nll": loss}

    return jax.jit(step)


# ---------------------------------------------------------------- floors


def decoder_out_dim(obs_dim: int, act_dim: int, cfg: CNPConfig) -> int:
    """Width of the library decoder's output layer (2 obs_dim, plus a termination logit if any)."""
    normalizer, _ = synthetic(obs_dim, act_dim, n_batches=1, per_batch=2)
    shapes = jax.eval_shape(lambda: CNP(obs_dim, act_dim, cfg).init(jax.random.PRNGKey(0), normalizer))
    layers = _layers(shapes.net["decoder"])
    return layers[-1]["kernel"].shape[-1]


def traffic_and_flops(batch_tasks: int, obs_dim: int, act_dim: int, cfg: CNPConfig,
                      split: bool = False, bytes_per_activation: int = 4) -> dict:
    """A memory-traffic floor and the FLOPs of one training step (see RESULTS.md).

    Activations: every layer input/output tensor kept for the backward pass, counted 5 times
    (forward: written once, read once by the next op; backward: read once; its gradient written
    once and read once). Parameters: read in forward and backward, gradient written, Adam reads
    grad, m, v, param and writes m, v, param (10 passes, float32). Batch gather: the gathered
    rows read from the dataset and the batch written (2 passes, float32).
    """
    nc, nt = batch_tasks * N_CONTEXT, batch_tasks * N_TARGET
    enc_in = 2 * obs_dim + act_dim
    dec_in = obs_dim + act_dim + (0 if split else cfg.latent_dim)
    enc_widths = [*cfg.encoder_hidden, cfg.latent_dim]
    dec_widths = [*cfg.decoder_hidden, decoder_out_dim(obs_dim, act_dim, cfg)]
    enc_act = nc * (enc_in + sum(enc_widths))
    dec_act = nt * (dec_in + sum(dec_widths) + 3 * obs_dim)  # + sigma, delta, nll terms
    act_bytes = 5 * (enc_act + dec_act) * bytes_per_activation
    params = 0
    for fan_in, widths in ((enc_in, enc_widths), (obs_dim + act_dim + cfg.latent_dim, dec_widths)):
        for w in widths:
            params += fan_in * w + w
            fan_in = w
    param_bytes = 10 * params * 4
    gather_bytes = 2 * (nc + nt) * (2 * obs_dim + act_dim) * 4
    total = act_bytes + param_bytes + gather_bytes
    fwd = 0
    for n, fan_in, widths in ((nc, enc_in, enc_widths), (nt, obs_dim + act_dim + cfg.latent_dim, dec_widths)):
        for w in widths:
            fwd += 2 * n * fan_in * w
            fan_in = w
    flops = 3 * fwd  # forward + backward (two matmuls per layer)
    return {"activation_elements": enc_act + dec_act, "activation_bytes": act_bytes,
            "parameters": params, "parameter_bytes": param_bytes, "gather_bytes": gather_bytes,
            "total_bytes": total, "hbm_floor_s_h100": total / H100_HBM_BYTES_PER_S,
            "flops": flops, "flop_floor_s_h100": {k: flops / v for k, v in H100_FLOPS.items()}}


# ---------------------------------------------------------------- the benchmark


def time_library(obs_dim, act_dim, batch_tasks, repeats, precision=None):
    normalizer, data = synthetic(obs_dim, act_dim)
    trainer = CNPTrainer(CNP(obs_dim, act_dim, cnp_config(batch_tasks)))
    if precision is None:
        step = jax.jit(trainer.step)
    else:
        def step(state, key, data, _f=jax.jit(trainer.step)):
            with jax.default_matmul_precision(precision):
                return _f(state, key, data)
    holder = {"state": trainer.init(jax.random.PRNGKey(0), normalizer), "i": 0}

    def once():
        holder["i"] += 1
        holder["state"], metrics = step(holder["state"], jax.random.PRNGKey(holder["i"]), data)
        return holder["state"], metrics

    return common.time_call(once, repeats, warmup=2)


def time_variant(obs_dim, act_dim, batch_tasks, repeats, dtype, split, packed):
    normalizer, data = synthetic(obs_dim, act_dim)
    cnp = CNP(obs_dim, act_dim, cnp_config(batch_tasks))
    trainer = CNPTrainer(cnp)
    packed_data = pack(data) if packed else None
    step = variant_step(cnp, dtype, split, packed)
    state0 = trainer.init(jax.random.PRNGKey(0), normalizer)
    # the f32 variants compute the library's loss: check on one batch
    _, m_lib = jax.jit(trainer.step)(state0, jax.random.PRNGKey(123), data)
    _, m_var = step(state0, jax.random.PRNGKey(123), data, packed_data)
    lib_loss = m_lib["loss"] if "loss" in m_lib else m_lib["nll"]
    diff = abs(float(lib_loss) - float(m_var["nll"]))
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
    sizes = [64, 256] if quick else [64, 256, 1024, 4096]
    repeats = 3 if quick else (20 if gpu else 5)
    record: dict = {"n_context": N_CONTEXT, "n_targets": N_TARGET,
                    "cnp_config": dataclasses.asdict(CNPConfig()),
                    "default_matmul_precision": str(jax.config.jax_default_matmul_precision),
                    "sweep": []}
    rows = []
    for env_name, (obs_dim, act_dim) in DIMS.items():
        for b in sizes:
            reps = repeats if (gpu or b <= 1024) else 3
            t = time_library(obs_dim, act_dim, b, reps)
            rate = b * (N_CONTEXT + N_TARGET) / t["median_s"]
            floor = traffic_and_flops(b, obs_dim, act_dim, cnp_config(b))
            record["sweep"].append({"dims": env_name, "obs_dim": obs_dim, "act_dim": act_dim,
                                    "batch_tasks": b, "timing": t, "transitions_per_s": rate,
                                    "floor": floor})
            rows.append([env_name, b, common.fmt_s(t["median_s"]), common.fmt_rate(rate),
                         common.fmt_s(floor["hbm_floor_s_h100"])])
    record["sweep_table"] = common.print_table(
        f"CNP training step, {N_CONTEXT} context + {N_TARGET} targets per task "
        f"({common.hardware()['label']})",
        ["dims", "tasks per batch", "median / step", "transitions/s", "H100 HBM floor (f32)"], rows)

    # variants at the largest (GPU) or a moderate (CPU) batch, Walker dims
    b = sizes[-1] if gpu else (64 if quick else 256)
    obs_dim, act_dim = DIMS["walker"]
    reps = 3 if quick else (20 if gpu else 3)
    variants = [("library CNPTrainer.step", lambda: time_library(obs_dim, act_dim, b, reps), False, 4),
                ("library, matmul precision float32",
                 lambda: time_library(obs_dim, act_dim, b, reps, "float32"), False, 4),
                ("library, matmul precision bfloat16",
                 lambda: time_library(obs_dim, act_dim, b, reps, "bfloat16"), False, 4),
                ("split decoder (f32)",
                 lambda: time_variant(obs_dim, act_dim, b, reps, jnp.float32, True, False), True, 4),
                ("split decoder + packed gather (f32)",
                 lambda: time_variant(obs_dim, act_dim, b, reps, jnp.float32, True, True), True, 4),
                ("bf16 activations",
                 lambda: time_variant(obs_dim, act_dim, b, reps, jnp.bfloat16, False, False), False, 2),
                ("split + packed + bf16 activations",
                 lambda: time_variant(obs_dim, act_dim, b, reps, jnp.bfloat16, True, True), True, 2)]
    if not gpu:  # bf16 matmuls are emulated on this CPU: not informative, and slow
        variants = [v for v in variants if "bf16" not in v[0] and "bfloat16" not in v[0]]
    results, rows = [], []
    for label, fn, split, nbytes in variants:
        try:
            t = fn()
        except Exception as err:  # a variant must not sink the suite while cnp.py changes
            print(f"[cnp_throughput] variant {label!r} failed: {err!r}")
            results.append({"variant": label, "error": repr(err)})
            continue
        floor = traffic_and_flops(b, obs_dim, act_dim, cnp_config(b), split=split,
                                  bytes_per_activation=nbytes)
        results.append({"variant": label, "timing": t, "floor": floor})
        base = next(r["timing"]["median_s"] for r in results if "timing" in r)
        rows.append([label, common.fmt_s(t["median_s"]), f"{base / t['median_s']:.2f}x",
                     common.fmt_s(floor["hbm_floor_s_h100"]),
                     f"{t.get('loss_abs_diff_vs_library', 0.0):.1e}"])
    record["variants"] = {"batch_tasks": b, "dims": "walker", "results": results}
    record["variants_table"] = common.print_table(
        f"CNP step variants, Walker dims, {b} tasks x ({N_CONTEXT} + {N_TARGET})",
        ["variant", "median / step", "speed-up", "H100 HBM floor", "loss diff vs library"], rows)
    common.write_record(out, "cnp_throughput", record, quick)
    return record


def main() -> None:
    args = common.parser(__doc__.splitlines()[0]).parse_args()
    run(args.quick, args.out)


if __name__ == "__main__":
    main()
