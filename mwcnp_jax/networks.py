"""Flax modules: the Gaussian meta-policy, the learned pseudo-advantage and the CNP's encoder and
decoder. Each acts on one unbatched example (or any leading batch shape); callers add ``vmap``.
Pure helpers below the modules turn parameter pytrees into log-probabilities and samples.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

Activation = Literal["tanh", "relu", "identity"]
ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": jnp.tanh,
    "relu": nn.relu,
    "identity": lambda x: x,
}


class ConcatDense(nn.Module):
    """``concat(parts, -1) @ kernel + bias`` computed as ``sum_i parts[i] @ kernel[rows_i] + bias``.

    The same function and parameters as ``nn.Dense`` on the concatenation, but a part with fewer
    leading axes (a task latent ``[latent_dim]`` beside targets ``[n, d]``) is multiplied once and
    broadcast instead of being copied to every row first. Parts broadcast like numpy arrays.
    """

    features: int
    kernel_init: Callable = nn.initializers.lecun_normal()
    dtype: Any = None

    @nn.compact
    def __call__(self, parts: Sequence[jax.Array]) -> jax.Array:
        widths = [p.shape[-1] for p in parts]
        kernel = self.param("kernel", self.kernel_init, (sum(widths), self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        dtype = self.dtype or jnp.result_type(*parts, kernel, bias)  # as nn.Dense promotes
        out, row = bias.astype(dtype), 0
        for part, width in zip(parts, widths, strict=True):
            out = out + jnp.dot(part.astype(dtype), kernel[row : row + width].astype(dtype))
            row += width
        return out


class MLP(nn.Module):
    """Dense layers with ``activation`` between them and a linear output of ``out_dim``.

    ``x`` is an array or a sequence of parts read as their concatenation (see
    :class:`ConcatDense`). ``dtype`` is the computation dtype (parameters stay float32).
    """

    hidden: Sequence[int]
    out_dim: int
    activation: str = "tanh"
    kernel_init: Callable = nn.initializers.lecun_normal()
    dtype: Any = None

    @nn.compact
    def __call__(self, x: jax.Array | Sequence[jax.Array]) -> jax.Array:
        act = ACTIVATIONS[self.activation]
        widths = (*self.hidden, self.out_dim)
        parts = tuple(x) if isinstance(x, (list, tuple)) else (x,)
        h = ConcatDense(widths[0], self.kernel_init, self.dtype, name="Dense_0")(parts)
        for i, width in enumerate(widths[1:], start=1):
            dense = nn.Dense(width, kernel_init=self.kernel_init, dtype=self.dtype, name=f"Dense_{i}")
            h = dense(act(h))
        return h


# NoRML's policy and advantage weights: truncated normal (std 0.1), zero biases.
NORML_INIT = nn.initializers.truncated_normal(stddev=0.1)


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian policy: an MLP mean (unsquashed) and one learned log-std per action.

    ``__call__(obs [..., obs_dim]) -> (mean [..., act_dim], log_std [act_dim])``; the log-std is
    the parameter ``log_std``, raised to ``log_std_floor`` where it lies below (None: no floor).
    """

    act_dim: int
    hidden: Sequence[int] = (50, 50)
    activation: str = "tanh"
    log_std_init: float = -0.75
    log_std_floor: float | None = None

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean = MLP(self.hidden, self.act_dim, self.activation, NORML_INIT)(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.log_std_init), (self.act_dim,))
        if self.log_std_floor is not None:
            log_std = jnp.maximum(log_std, self.log_std_floor)
        return mean, log_std


class PseudoAdvantage(nn.Module):
    """NoRML's learned advantage ``A_psi(s, a, s') -> []`` (leading batch shapes allowed)."""

    hidden: Sequence[int] = (50, 50)
    activation: str = "tanh"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        x = jnp.concatenate([next_obs, obs, action], axis=-1)
        return MLP(self.hidden, 1, self.activation, NORML_INIT)(x)[..., 0]


class CNPEncoder(nn.Module):
    """CNP encoder ``g(s, a, s') -> r [latent_dim]`` (ReLU MLP, computed in ``dtype``)."""

    hidden: Sequence[int] = (128, 128, 128)
    latent_dim: int = 128
    dtype: Any = None

    @nn.compact
    def __call__(self, obs, action, next_obs) -> jax.Array:
        x = jnp.concatenate([obs, action, next_obs], axis=-1)
        return MLP(self.hidden, self.latent_dim, "relu", dtype=self.dtype)(x)


class CNPDecoder(nn.Module):
    """CNP decoder ``f([s, a] ++ r) -> (mu, sigma_raw [obs_dim], termination_logit [])``.

    The termination logit comes from a second MLP that also reads the predicted mean ``mu``:
    whether an episode ends is a function of the next state. The latent ``r`` may have fewer
    leading axes than ``obs`` (one latent for many queries): the first layers multiply it once.
    """

    obs_dim: int
    hidden: Sequence[int] = (128, 128)
    dtype: Any = None

    @nn.compact
    def __call__(self, obs, action, latent) -> tuple[jax.Array, jax.Array, jax.Array]:
        query = jnp.concatenate([obs, action], axis=-1)
        out = MLP(self.hidden, 2 * self.obs_dim, "relu", dtype=self.dtype)((query, latent))
        mu, sigma_raw = out[..., : self.obs_dim], out[..., self.obs_dim :]
        head = MLP(self.hidden, 1, "relu", dtype=self.dtype)
        done_logit = head((query, latent, jax.lax.stop_gradient(mu)))[..., 0]
        return mu, sigma_raw, done_logit


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
    """Log density of a diagonal Gaussian, summed over the last axis -> ``x.shape[:-1]``."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi), axis=-1)
