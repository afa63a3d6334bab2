"""Multi-start fits: starting points, and the distinct optima the fits reached.

``MultiStart(starts=N)`` (a study's ``starts = N``) fits from N points at once, as one
batch of the compiled program (`_lm`): the configured start and N - 1 points drawn at
random (``seed``), each
component independently:

- bounded above and below (``lo > 0``): log-uniform on ``[lo, hi]``; ``lo = 0``:
  uniform;
- unbounded above: log-uniform within a factor ``spread`` (default 10) of its start,
  kept above ``lo``;
- sensor offsets and biases: their start (0).

The fits are then grouped into optima, best first: a fit belongs to an optimum if its
loss is within `SAME_OPTIMUM` (0.1 %) of the optimum's best fit and that fit's
Gauss-Newton model ``L + du^T H du`` predicts no more than that relative rise on the way
to it. So two minima of equal loss (symmetric data) are two optima, while fits spread
along a flat valley (a combination the data cannot determine) are one optimum with many
parameter values, which the identifiability report (`_statistics`) names.
"""

import math

import numpy as np

from ._parameters import Component

#: Relative loss difference within which two fits reached the same optimum.
SAME_OPTIMUM = 1e-3


def starting_points(
    free: list[Component], p0: np.ndarray, n: int, spread: float, seed: int
) -> np.ndarray:
    """``(n, P)`` natural starting points; the first is ``p0``."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, len(free)))
    out[0] = p0
    for j, c in enumerate(free):
        draw = rng.uniform(size=n - 1)
        if c.signed:
            out[1:, j] = p0[j]  # sensor offsets and biases start at 0 in every start
        elif math.isfinite(c.hi):
            # Just inside the bounds: the transform saturates at them.
            lo = c.lo + 1e-6 * (c.hi - c.lo)
            hi = c.hi - 1e-6 * (c.hi - c.lo)
            if c.lo > 0:
                vals = np.exp(np.log(lo) + draw * (np.log(hi) - np.log(lo)))
            else:
                vals = lo + draw * (hi - lo)
        else:
            vals = p0[j] * np.exp((2 * draw - 1) * math.log(spread))
            vals = np.maximum(vals, c.lo + 1e-3 * (p0[j] - c.lo))
        out[1:, j] = vals
    return out


def optima(
    values: np.ndarray,
    ok: np.ndarray,
    converged: np.ndarray,
    params: np.ndarray,
    names: list[str],
    u: np.ndarray | None = None,
    hessians: np.ndarray | None = None,
) -> list[dict]:
    """The distinct optima, best first: loss, how many fits reached it (and how many of
    them converged), which fits (indices into the starts), and the best fit's
    parameters. ``u`` ``(B, P)`` and ``hessians`` ``(B, P, P)`` (Gauss-Newton, in ``u``)
    separate optima of equal loss; without them fits are grouped by loss alone."""
    order = [int(b) for b in np.argsort(np.where(ok, values, np.inf)) if ok[b]]
    groups: list[list[int]] = []
    for b in order:
        for g in groups:
            head = g[0]
            if values[b] > values[head] * (1 + SAME_OPTIMUM):
                continue
            if hessians is not None:
                du = u[b] - u[head]
                if float(du @ hessians[head] @ du) > SAME_OPTIMUM * values[head]:
                    continue
            g.append(b)
            break
        else:
            groups.append([b])
    return [
        {
            "loss": float(values[g[0]]),
            "starts": len(g),
            "converged": int(np.sum(converged[g])),
            "members": g,
            "parameters": dict(zip(names, map(float, params[g[0]]), strict=True)),
        }
        for g in groups
    ]
