"""Validating one key's values: a scalar from a file, or a list of members' values.

Both paths are one code: a run's value is checked as a batch of one. Checks are
vectorised over the members (NumPy), so validating a 10,000-member sweep axis costs
about as much as validating one value; an error names the first offending member.
"""

from typing import Any

import numpy as np

from .._errors import ConfigError
from .._regolith import GRAVITY
from ._keys import Key, get


class MemberError(ConfigError):
    """A bad value of one member of a batch; ``member`` is its index (None: all)."""

    def __init__(self, message: str, member: int | None = None):
        super().__init__(message)
        self.member = member


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _type_name(v: Any) -> str:
    return f"{type(v).__name__} {v!r}"


def gravity_value(value: Any) -> float:
    """A gravity name (``earth``, ``moon``, ``mars``) or a number, m/s^2."""
    return float(_gravity([value])[0])


def _gravity(values: list) -> np.ndarray:
    out = np.empty(len(values))
    for i, v in enumerate(values):
        if isinstance(v, str):
            if v.lower() not in GRAVITY:
                raise MemberError(
                    f"gravity must be one of {', '.join(map(repr, GRAVITY))} or a number in "
                    f"m/s^2; got {v!r}",
                    i,
                )
            out[i] = GRAVITY[v.lower()]
        elif _is_number(v):
            out[i] = v
        else:
            raise MemberError(f"gravity must be a name or a number, got {_type_name(v)}", i)
    _check_bounds("gravity", out, get("gravity").bounds)
    return out


def _check_bounds(name: str, arr: np.ndarray, bounds) -> None:
    """``arr``: shape ``(members, ...)``; raises for the first non-finite or out-of-bounds
    value, naming the component of a list key (``control.kp[1]``)."""
    bad = ~np.isfinite(arr)
    why = "finite"
    if not bad.any():
        bad = ~bounds.contains(arr)
        why = bounds.describe()
    if bad.any():
        index = np.argwhere(bad)[0]
        member, comp = int(index[0]), tuple(int(j) for j in index[1:])
        where = name + "".join(f"[{j}]" for j in comp)
        raise MemberError(f"{where} must be {why}, got {float(arr[tuple(index)]):g}", member)


def numbers(key: Key, values: list, *, is_list: bool, length: int | None = None) -> np.ndarray:
    """Validate members' values of a numeric key: shape ``(members,)`` for a scalar key,
    ``(members, n)`` for a list key (every member the same ``n``)."""
    name = key.name
    if key.kind == "gravity":
        return _gravity(values)
    if not is_list:
        for i, v in enumerate(values):
            if not _is_number(v):
                raise MemberError(f"{name} must be a number, got {_type_name(v)}", i)
        arr = np.asarray(values, dtype=float)
    else:
        n = None
        for i, v in enumerate(values):
            if not isinstance(v, list):
                raise MemberError(f"{name} must be a list of numbers, got {_type_name(v)}", i)
            if length is not None and len(v) != length:
                raise MemberError(f"{name} must have {length} values, got {len(v)}", i)
            if n is None:
                n = len(v)
            elif len(v) != n:
                raise MemberError(
                    f"{name}: members differ in model structure (lists of {n} and {len(v)} "
                    "values); run one sweep per structure",
                    None,
                )
            for j, x in enumerate(v):
                if not _is_number(x):
                    raise MemberError(f"{name}[{j}] must be a number, got {_type_name(x)}", i)
        arr = np.asarray(values, dtype=float).reshape(len(values), n or 0)
    _check_bounds(name, arr, key.bounds)
    return arr


def choice(key: Key, value: Any) -> str:
    if not isinstance(value, str) or value not in key.choices:
        raise ConfigError(
            f"{key.name} must be one of {', '.join(map(repr, key.choices))}; got {value!r}"
        )
    return value


#: The largest integer a key takes: the solver counts its steps in a 64-bit integer, and
#: a larger step budget fails in the solve, after the configuration was accepted.
MAX_INTEGER = 2**63 - 1


def integer(key: Key, value: Any) -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, int)
        or not key.bounds.contains(value)
        or value > MAX_INTEGER
    ):
        raise ConfigError(f"{key.name} must be a positive integer below 2**63, got {value!r}")
    return value


def strictly_increasing(name: str, arr: np.ndarray, minimum: int = 1) -> None:
    """``arr``: ``(members, n)``."""
    if arr.shape[1] < minimum:
        raise MemberError(
            f"{name} must hold at least {minimum} depth{'s' if minimum > 1 else ''}", None
        )
    bad = ~np.all(np.diff(arr, axis=1) > 0, axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise MemberError(f"{name} must be strictly increasing, got {arr[i].tolist()}", i)
