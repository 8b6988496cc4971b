"""The CNP encoder and its masked mean over each task's context as Pallas kernels (benchmark-only).

``fused_latent`` computes what ``CNP.latent`` computes for a batch of tasks: the ReLU MLP of every
context point and the mask-weighted mean of its outputs per task, in one ``pallas_call`` in which
each program takes ``tasks_per_program`` tasks, one task (its context rows) at a time. No encoder
activation reaches HBM: the forward writes only the ``[tasks, latent]`` latents. Its
``jax.custom_vjp`` keeps no activations either (the residuals are the inputs and the parameters);
the backward is a second ``pallas_call`` that recomputes each task's activations inside the kernel,
backpropagates the latent's cotangent through them and accumulates the parameter gradients of its
tasks in the loop; each program writes its partial sums, which plain JAX adds over the programs.

Triton's constraints are met by padding with zeros (exact: padded units have zero weights in and
out): feature, width and context sizes to powers of two of at least 16, the task count to a
multiple of ``tasks_per_program``. The inputs are data, not differentiated (``stop_gradient``).
Off a GPU the kernels run with ``interpret=True`` (for tests only: far too slow to time).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

F32 = jnp.float32
CONTRACT_ROWS = (((0,), (0,)), ((), ()))  # a^T b
CONTRACT_COLS = (((1,), (1,)), ((), ()))  # a b^T
TRITON = pltriton.CompilerParams(num_stages=1)  # Triton, not Mosaic GPU (jax 0.10+ default); no
# software pipelining: its buffers of the loop's loads exceeded the H100's shared memory


def _size(n: int) -> int:
    """A Triton-friendly block dimension: a power of two, at least 16 (``tl.dot``'s minimum)."""
    return max(16, pl.next_power_of_2(n))


def _pad(a: jax.Array, shape) -> jax.Array:
    return jnp.pad(a, [(0, s - d) for s, d in zip(shape, a.shape, strict=True)])


def _mlp_rows(x, w_refs, b_refs, dtype):
    """The ReLU MLP of one task's rows ``x [rows, in]`` -> (each layer's input, output); matmul
    inputs in ``dtype``, accumulation and activations in float32."""
    inputs, h = [], x
    for i, (w_ref, b_ref) in enumerate(zip(w_refs, b_refs, strict=True)):
        inputs.append(h)
        z = jnp.dot(h.astype(dtype), w_ref[...].astype(dtype), preferred_element_type=F32) + b_ref[...]
        h = jnp.maximum(z, 0.0) if i < len(w_refs) - 1 else z
    return inputs, h


def _task_rows(j, n_context: int):
    return pl.ds(pl.multiple_of(j * n_context, n_context), n_context)


def _forward_kernel(n_layers, tasks, n_context, dtype, x_ref, wt_ref, *refs):
    """``latent[j] = sum_c wt[j, c] * mlp(x[j, c])`` for each of this program's tasks ``j``."""
    w_refs, b_refs, (out_ref,) = refs[:n_layers], refs[n_layers : 2 * n_layers], refs[2 * n_layers :]

    def task(j, carry):
        rows = _task_rows(j, n_context)
        _, code = _mlp_rows(x_ref[rows, :], w_refs, b_refs, dtype)
        out_ref[pl.ds(j, 1), :] = jnp.sum(code * wt_ref[rows, :], axis=0, keepdims=True)
        return carry

    jax.lax.fori_loop(0, tasks, task, 0)


def _backward_kernel(n_layers, tasks, n_context, dtype, x_ref, wt_ref, g_ref, *refs):
    """This program's partial parameter gradients, given the latents' cotangent ``g``: each task's
    activations are recomputed from ``x``, then backpropagated."""
    n = n_layers
    w_refs, b_refs, dw_refs, db_refs = refs[:n], refs[n : 2 * n], refs[2 * n : 3 * n], refs[3 * n :]

    def task(j, acc):
        dws, dbs = list(acc[0]), list(acc[1])
        rows = _task_rows(j, n_context)
        inputs, _ = _mlp_rows(x_ref[rows, :], w_refs, b_refs, dtype)
        dz = wt_ref[rows, :] * g_ref[pl.ds(j, 1), :]  # d loss / d (last layer's output)
        for i in reversed(range(n)):
            h = inputs[i]
            dws[i] += jax.lax.dot_general(
                h.astype(dtype), dz.astype(dtype), CONTRACT_ROWS, preferred_element_type=F32
            )
            dbs[i] += jnp.sum(dz, axis=0, keepdims=True)
            if i > 0:  # through layer i's matmul, then the ReLU that made its input
                dh = jax.lax.dot_general(
                    dz.astype(dtype), w_refs[i][...].astype(dtype), CONTRACT_COLS, preferred_element_type=F32
                )
                dz = jnp.where(h > 0, dh, 0.0)
        return tuple(dws), tuple(dbs)

    zeros = lambda refs: tuple(jnp.zeros(r.shape, F32) for r in refs)
    dws, dbs = jax.lax.fori_loop(0, tasks, task, (zeros(dw_refs), zeros(db_refs)))
    for ref, value in zip((*dw_refs, *db_refs), (*dws, *dbs), strict=True):
        ref[...] = value


def _whole(a: jax.Array) -> pl.BlockSpec:
    """The whole (2-d) array in every program."""
    return pl.BlockSpec(a.shape, lambda g: (0, 0))


def _rows(n_rows: int, width: int) -> pl.BlockSpec:
    """Program ``g``'s ``n_rows`` rows."""
    return pl.BlockSpec((n_rows, width), lambda g: (g, 0))


def _specs(tasks: int, n_context: int, x, ws, bs) -> list[pl.BlockSpec]:
    rows = tasks * n_context
    return [_rows(rows, x.shape[1]), _rows(rows, 1), *map(_whole, ws), *map(_whole, bs)]


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _latent(config, ws, bs, x, wt):
    return _latent_fwd(config, ws, bs, x, wt)[0]


def _latent_fwd(config, ws, bs, x, wt):
    tasks, n_context, dtype, interpret = config
    n_tasks, width = x.shape[0] // n_context, ws[-1].shape[1]
    latent = pl.pallas_call(
        functools.partial(_forward_kernel, len(ws), tasks, n_context, dtype),
        out_shape=jax.ShapeDtypeStruct((n_tasks, width), F32),
        grid=(n_tasks // tasks,),
        in_specs=_specs(tasks, n_context, x, ws, bs),
        out_specs=_rows(tasks, width),
        interpret=interpret,
        compiler_params=TRITON,
        name="cnp_encoder_fwd",
    )(x, wt, *ws, *bs)
    return latent, (ws, bs, x, wt)


def _latent_bwd(config, residuals, g):
    tasks, n_context, dtype, interpret = config
    ws, bs, x, wt = residuals
    programs = x.shape[0] // (tasks * n_context)
    out_shape = [jax.ShapeDtypeStruct((programs * w.shape[0], w.shape[1]), F32) for w in ws] + [
        jax.ShapeDtypeStruct((programs, b.shape[1]), F32) for b in bs
    ]
    specs = _specs(tasks, n_context, x, ws, bs)
    parts = pl.pallas_call(
        functools.partial(_backward_kernel, len(ws), tasks, n_context, dtype),
        out_shape=out_shape,
        grid=(programs,),
        in_specs=[*specs[:2], _rows(tasks, g.shape[1]), *specs[2:]],
        out_specs=[_rows(w.shape[0], w.shape[1]) for w in ws] + [_rows(1, b.shape[1]) for b in bs],
        interpret=interpret,
        compiler_params=TRITON,
        name="cnp_encoder_bwd",
    )(x, wt, g, *ws, *bs)
    summed = [p.reshape(programs, -1, p.shape[1]).sum(0) for p in parts]
    n = len(ws)
    return tuple(summed[:n]), tuple(summed[n:]), jnp.zeros_like(x), jnp.zeros_like(wt)


_latent.defvjp(_latent_fwd, _latent_bwd)


def fused_latent(
    layers: list[dict],
    x: jax.Array,
    mask: jax.Array,
    dtype=F32,
    tasks_per_program: int = 16,
    interpret: bool | None = None,
) -> jax.Array:
    """``CNP.latent`` of every task: ``x [tasks, context, features]`` (the encoder's standardised
    inputs), ``mask [tasks, context]``, ``layers`` the encoder's Dense params (``kernel``, ``bias``)
    -> ``[tasks, latent_dim]`` float32, differentiable in ``layers``. ``interpret``: run the
    kernels in Pallas's interpreter (default: unless on a GPU)."""
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    n_tasks, n_context, _ = x.shape
    tasks = min(tasks_per_program, pl.next_power_of_2(n_tasks))
    n_tasks_p, n_context_p = pl.cdiv(n_tasks, tasks) * tasks, _size(n_context)
    dims = [_size(layers[0]["kernel"].shape[0]), *(_size(layer["kernel"].shape[1]) for layer in layers)]
    ws = tuple(_pad(layer["kernel"], (a, b)) for layer, a, b in zip(layers, dims[:-1], dims[1:], strict=True))
    bs = tuple(_pad(layer["bias"][None], (1, b)) for layer, b in zip(layers, dims[1:], strict=True))
    mask = mask.astype(F32)
    wt = mask / jnp.maximum(jnp.sum(mask, -1, keepdims=True), 1.0)
    x = jax.lax.stop_gradient(_pad(x.astype(F32), (n_tasks_p, n_context_p, dims[0])))
    wt = jax.lax.stop_gradient(_pad(wt, (n_tasks_p, n_context_p)))
    config = (tasks, n_context_p, jnp.dtype(dtype), bool(interpret))
    latent = _latent(config, ws, bs, x.reshape(-1, dims[0]), wt.reshape(-1, 1))
    return latent[:n_tasks, : layers[-1]["kernel"].shape[1]]
