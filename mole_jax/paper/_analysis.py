"""Numbers the checks use: columns as arrays, monotonicity, values at a planned depth,
verdicts and formatting; the paper's scales (Table 1, Moon)."""

import math

import numpy as np

#: ``t1 = 2 pi sqrt(m/k1)``, s, and ``v1 = L_B/t1``, m/s, for Table 1 (m = 1 kg,
#: k1 = 10 N/m, L_B = 1 m): the time and speed scales of the dimensionless plots
#: (docs/model.md section 8).
T1 = 2 * math.pi * math.sqrt(1.0 / 10.0)
V1 = 1.0 / T1


def column(f, name: str) -> np.ndarray:
    """Variable ``name`` of the flat dataset ``f`` as floats, shape ``(member, ...)``."""
    return np.asarray(f[name].values, dtype=float)


def verdict(ok: bool) -> str:
    return "reproduced" if ok else "not reproduced"


def fmt(xs, spec: str = ".4g") -> str:
    """``1.23, 4.56``: numbers joined for a result text."""
    return ", ".join(format(float(x), spec) for x in xs)


def increasing(xs) -> bool:
    return bool(np.all(np.diff(np.asarray(xs, dtype=float)) > 0))


def decreasing(xs) -> bool:
    return bool(np.all(np.diff(np.asarray(xs, dtype=float)) < 0))


def at_depth(f, i: int, name: str, depth: float) -> float:
    """``name`` of member ``i`` where its planned depth ``x_ref`` (m) first reaches
    ``depth`` (m), interpolated linearly between saved states."""
    xr = column(f, "x_ref")[i]
    v = column(f, name)[i]
    k = int(np.searchsorted(xr, depth))
    k = min(max(k, 1), len(xr) - 1)
    w = (depth - xr[k - 1]) / (xr[k] - xr[k - 1]) if xr[k] != xr[k - 1] else 1.0
    return float(v[k - 1] + np.clip(w, 0, 1) * (v[k] - v[k - 1]))


def where_max(values: np.ndarray, select: np.ndarray) -> float:
    """The largest of ``values`` where ``select`` holds (NaN-aware)."""
    return float(np.nanmax(np.where(select, values, np.nan)))
