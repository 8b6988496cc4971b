"""Valid ranges of config fields, written once beside the fields as interval strings.

A config dataclass lists ``RANGES: ClassVar[dict[str, str]]``, e.g.
``{"gamma": "(0, 1]", "n_steps": "(0, inf)"}``, and its ``__post_init__`` calls :func:`check_ranges`. Brackets are
closed, parentheses open; a float must also be finite unless the interval closes on ``inf``; a
tuple field (layer widths) must have every element in range. The message names the field as the
command line spells its section: ``norml.gamma must be in (0, 1], got 1.5``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

from mwcnp_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Interval:
    low: float
    high: float
    low_closed: bool
    high_closed: bool
    text: str

    def __contains__(self, value: Any) -> bool:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if math.isnan(value) or (math.isinf(value) and not (value == self.high and self.high_closed)):
            return False
        above = value >= self.low if self.low_closed else value > self.low
        below = value <= self.high if self.high_closed else value < self.high
        return above and below

    def describe(self) -> str:
        if self.text == "(0, inf)":
            return "positive"
        if self.text == "[0, inf)":
            return "non-negative and finite"
        return f"in {self.text}"


@functools.cache
def parse_interval(text: str) -> Interval:
    """``"(0, 1]"`` -> an :class:`Interval` (bounds: numbers, ``inf`` or ``-inf``)."""
    if len(text) < 5 or text[0] not in "([" or text[-1] not in ")]" or text.count(",") != 1:
        raise ValueError(f"not an interval: {text!r}")
    low, high = (float(part) for part in text[1:-1].split(","))
    return Interval(low, high, text[0] == "[", text[-1] == "]", text)


def field_errors(config: Any, ranges: dict[str, str], section: str) -> list[str]:
    """One message per field of ``config`` outside its interval in ``ranges``."""
    errors = []
    for name, text in ranges.items():
        value, interval = getattr(config, name), parse_interval(text)
        values = value if isinstance(value, tuple) else (value,)
        if not all(v in interval for v in values):
            prefix = f"{section}." if section else ""
            what = "every element of " if isinstance(value, tuple) else ""
            errors.append(f"{what}{prefix}{name} must be {interval.describe()}, got {value!r}")
    return errors


def check_ranges(config: Any, ranges: dict[str, str], section: str) -> None:
    """Raise :class:`~mwcnp_jax.errors.ConfigError` (a ``ValueError``) naming the first field of
    ``config`` outside its range."""
    errors = field_errors(config, ranges, section)
    if errors:
        raise ConfigError(errors[0])
