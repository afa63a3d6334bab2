"""Outliers: residuals far outside the rest, by a robust scale, and the robust fit's
scale.

Per reference and channel, the scaled residuals ``r_k`` of the fit (`_problem`) get the
robust standard deviation ``sigma = 1.4826 median |r - median r|`` (the median absolute
deviation, MAD, scaled to be the standard deviation for Gaussian noise; one gross
outlier moves it by a fraction of ``1/n``, unlike the RMS). A sample whose standardised
residual ``|r_k| / sigma`` exceeds `OUTLIER_THRESHOLD` (5) is reported: for Gaussian
noise such a value has probability 6e-7, so a 100,000-sample log gives a false alarm
with probability 6 %.

The robust fit (``calibrate(robust=Robust())``, a study's ``robust = true``: a `Robust`
loss whose scale is estimated) uses Huber's loss (or Cauchy's, if asked for) with
``delta = c sigma`` per reference and channel, ``c`` = 1.345 for Huber and 2.385 for
Cauchy (95 % efficiency for Gaussian noise), ``sigma`` re-estimated from the residuals
after each fit (the first is least squares) until it changes by less than 10 %.
"""

import numpy as np

from ._references import CHANNEL_UNITS, CHANNELS, PreparedReference

#: Standardised residual (in robust standard deviations) beyond which a sample is an
#: outlier.
OUTLIER_THRESHOLD = 5.0
#: ``delta / sigma`` of the robust losses (95 % efficiency for Gaussian noise).
EFFICIENCY_CONSTANT = {"huber": 1.345, "cauchy": 2.385}
_MAD_TO_SD = 1.4826


def robust_sigma(res: np.ndarray, refs: list[PreparedReference]) -> np.ndarray:
    """Per flat residual row, its (reference, channel) group's robust standard deviation
    of the scaled residuals ``res`` (1 where the channel is unused or has no spread)."""
    out, offset = [], 0
    for r in refs:
        block = res[offset : offset + r.ts.size * 6].reshape(r.ts.size, 6)
        sigma = np.ones((r.ts.size, 6))
        for j in range(6):
            used = r.mask[:, j] > 0
            if used.sum() < 2:
                continue
            x = block[used, j]
            s = _MAD_TO_SD * float(np.median(np.abs(x - np.median(x))))
            if s > 0:
                sigma[:, j] = s
        out.append(sigma.ravel())
        offset += r.ts.size * 6
    return np.concatenate(out)


def find_outliers(
    res: np.ndarray,
    preds: list,
    refs: list[PreparedReference],
    threshold: float = OUTLIER_THRESHOLD,
) -> list[dict]:
    """Samples whose standardised residual exceeds ``threshold``, largest first:
    reference, time (s), channel, data and model values and their difference (channel
    units), and the standardised residual ``z`` (data minus model, in robust standard
    deviations: the sign of ``data_minus_model``)."""
    sigma = robust_sigma(res, refs)
    found, offset = [], 0
    for r, pred in zip(refs, preds, strict=True):
        n = r.ts.size * 6
        # The residuals are model minus data (`_problem`): z is the other way round, as
        # a reader of "data 14.4, model 12.1 (+33 sd)" expects.
        z = (-res[offset : offset + n] / sigma[offset : offset + n]).reshape(r.ts.size, 6)
        pred = np.asarray(pred)
        for i, j in zip(*np.nonzero((np.abs(z) > threshold) & (r.mask > 0)), strict=True):
            c = CHANNELS[j]
            found.append(
                {
                    "reference": r.name,
                    "t": float(r.ts[i]),
                    "channel": c,
                    "unit": CHANNEL_UNITS[c],
                    "data": float(r.obs[i, j]),
                    "model": float(pred[i, j]),
                    "data_minus_model": float(r.obs[i, j] - pred[i, j]),
                    "z": float(z[i, j]),
                }
            )
        offset += n
    return sorted(found, key=lambda o: -abs(o["z"]))
