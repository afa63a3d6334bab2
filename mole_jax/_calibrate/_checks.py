"""Checks of scalar options (the fields of `_options`' objects, reference weights and
scales): each raises a one-line `ConfigError` naming the option and what it got."""

import math
from collections.abc import Sequence
from typing import Any

from .._errors import ConfigError


def check_choice(name: str, value: Any, allowed: Sequence[str]) -> None:
    """``value`` is one of the strings ``allowed``."""
    if not isinstance(value, str) or value not in allowed:
        raise ConfigError(f"{name} must be one of {', '.join(map(repr, allowed))}; got {value!r}")


def is_number(value: Any) -> bool:
    """An int or float, not a bool."""
    return not isinstance(value, bool) and isinstance(value, int | float)


def check_positive(name: str, value: Any, *, finite: bool = False) -> None:
    """``value`` is a number > 0 (and finite, if ``finite``)."""
    if not is_number(value) or not value > 0 or (finite and not math.isfinite(value)):
        raise ConfigError(f"{name} must be a positive number, got {value!r}")


def check_integer(name: str, value: Any, *, minimum: int) -> None:
    """``value`` is an int (not a bool) >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        kind = {0: "a non-negative integer", 1: "a positive integer"}.get(
            minimum, f"an integer >= {minimum}"
        )
        raise ConfigError(f"{name} must be {kind}, got {value!r}")
