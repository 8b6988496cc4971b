"""The test-time adaptation methods, one row of :data:`METHODS` each.

For one target task and one seed, every method starts from the same real data
(:class:`AdaptationData`) and is scored with the same evaluation noise:

* ``MWCNP``: the CNP is conditioned on the first real rollout (or its first ``n`` transitions),
  ``n_adaptation_rollouts - 1`` rollouts are imagined in it from the real initial observation with
  the stochastic meta-policy, and the inner step uses the real rollout plus the imagined ones.
* ``NORML-1``: one inner step from that same real rollout alone.
* ``ORACLE``: one inner step from ``n_adaptation_rollouts`` full real rollouts, sampled as in
  meta-training (``norml.sampler``; the first episode of the first one is the real rollout above).
* ``PRE``: the meta-policy ``theta``, not adapted.
* ``OFFSET``: ``theta + e``, NORML-1's inner step without its data-dependent gradient term (a
  diagnostic: how much of the adaptation the learned offset does alone; ``theta`` when the
  variant has no offset).
* ``DATA``: ``theta - alpha * grad``, NORML-1's inner step without the offset (a diagnostic: how
  much of the adaptation the data-dependent term does alone; ``NORML-1`` when the variant has no
  offset, ``theta`` for DR).

A method either takes one inner step from its own rollouts (``batch``) or is built from ``theta``
and the inner steps of the others (``policy``). Adding a method is one :class:`Method` row in
:data:`METHODS` and its function; the evaluation (:class:`mwcnp_jax.adapt.Evaluator`), the
``results.json`` rows, the tables and the figures read this registry when they run.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from mwcnp_jax.norml import InnerStep
from mwcnp_jax.rollout import Transition

REFERENCE = "PRE"
"""The unadapted method every row's ``frac_worse_than_pre`` is counted against."""


class AdaptationData(NamedTuple):
    """The adaptation data of one (task, seed): ``n = n_adaptation_rollouts`` rollouts of horizon ``T``."""

    real: Transition  # [n, T] real rollouts sampled as in meta-training
    one_real: Transition  # [1, T] the first episode of the first, its mask cut to the context
    imagined: Transition  # [n - 1, T] rollouts imagined in the CNP conditioned on one_real


class Style(NamedTuple):
    """How a method is drawn in every figure."""

    color: str  # a matplotlib colour
    marker: str  # a matplotlib marker
    layer: int  # figures draw methods in increasing layer (later ones on top, further right)


@dataclasses.dataclass(frozen=True)
class Method:
    """One adaptation method: its name, how its policy is made, how it is drawn and compared.

    Exactly one of ``batch`` and ``policy`` is given. ``batch(data) -> Transition [n, T]``: the
    rollouts of the method's own inner step (padded to ``n`` rollouts with masked-out ones, so
    every stepping method shares one traced step). ``policy(theta, steps) -> policy params``:
    the policy built from the meta-policy ``theta`` and ``steps``, the :class:`InnerStep` of every
    stepping method by name. ``paired`` / ``from_data``: the methods ``b`` of the paired
    differences ``name - b`` reported as the methods' comparison / as how much of the adaptation
    comes from data (:func:`pairs`).
    """

    name: str
    style: Style
    batch: Callable[[AdaptationData], Transition] | None = None
    policy: Callable[[dict, dict[str, InnerStep]], dict] | None = None
    paired: tuple[str, ...] = ()
    from_data: tuple[str, ...] = ()

    def __post_init__(self):
        if (self.batch is None) == (self.policy is None):
            raise ValueError(f"method {self.name!r} needs exactly one of batch and policy")

    @property
    def adapts(self) -> bool:
        """Whether the method takes an inner step from its own rollouts."""
        return self.batch is not None


def pad_rollouts(rollouts: Transition, n: int) -> Transition:
    """Pad ``[r, T]`` rollouts to ``[n, T]`` with masked-out copies (no effect on any loss)."""
    pad = lambda x: jnp.concatenate([x, jnp.zeros((n - x.shape[0], *x.shape[1:]), x.dtype)])
    return jax.tree_util.tree_map(pad, rollouts)


def _real_and_imagined(data: AdaptationData) -> Transition:
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), data.one_real, data.imagined)


METHODS: tuple[Method, ...] = (
    Method(
        "MWCNP",
        Style("tab:green", "D", 4),
        batch=_real_and_imagined,
        paired=("NORML-1", "ORACLE"),
    ),
    Method(
        "NORML-1",
        Style("tab:red", "o", 3),
        batch=lambda data: pad_rollouts(data.one_real, data.real.mask.shape[0]),
    ),
    Method("ORACLE", Style("tab:blue", "x", 5), batch=lambda data: data.real, from_data=("OFFSET",)),
    Method("PRE", Style("0.55", "s", 0), policy=lambda theta, steps: theta),
    Method(
        "OFFSET",
        Style("tab:purple", "v", 1),
        policy=lambda theta, steps: jax.tree_util.tree_map(jnp.add, theta, steps["NORML-1"].offset),
    ),
    Method(
        "DATA",
        Style("tab:brown", "^", 2),
        policy=lambda theta, steps: jax.tree_util.tree_map(jnp.subtract, theta, steps["NORML-1"].step),
        from_data=("PRE",),
    ),
)
"""The registry, in the order of the tables' rows."""


def names() -> tuple[str, ...]:
    """The registered methods' names, in the order of :data:`METHODS`."""
    return tuple(m.name for m in METHODS)


def by_name(name: str) -> Method:
    """The registered method ``name`` (``KeyError`` naming it where none is)."""
    for method in METHODS:
        if method.name == name:
            return method
    raise KeyError(f"no method {name!r} is registered (one of {', '.join(names())})")


def drawn(present) -> list[str]:
    """The registered methods among ``present`` (names), in the order figures draw them."""
    return [m.name for m in sorted(METHODS, key=lambda m: m.style.layer) if m.name in present]


def pairs(kind: Literal["paired", "from_data"]) -> tuple[tuple[str, str], ...]:
    """The ``(a, b)`` of the paired differences ``a - b`` of one kind (:class:`Method`'s field
    of that name), in the order of ``b``'s row, then ``a``'s."""
    order = {name: i for i, name in enumerate(names())}
    found = [(m.name, b) for m in METHODS for b in getattr(m, kind)]
    return tuple(sorted(found, key=lambda pair: (order.get(pair[1], len(order)), order[pair[0]])))
