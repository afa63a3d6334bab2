"""The loss of scaled residuals, written once for NumPy (`_lm`, on the host) and for
``jax.numpy`` (`_problem`, traced): ``xp`` is the array module, as in
`mole_jax.testset`.

``rho(r) = r^2`` (``"l2"``); Huber's ``r^2`` for ``|r| <= delta``, ``2 delta |r| -
delta^2`` beyond; Cauchy's ``delta^2 log(1 + r^2/delta^2)``. ``delta`` is in channel
scales (the residuals are scaled by each channel's scale, `_references`), a scalar or
one per residual.
"""

#: The losses, the default first.
LOSSES = ("l2", "huber", "cauchy")


def rho(xp, res, loss: str, delta):
    """The loss of scaled residuals ``res`` elementwise: ``"l2"``, ``"huber"`` or
    ``"cauchy"``."""
    if loss == "huber":
        a = xp.abs(res)
        return xp.where(a <= delta, res**2, 2 * delta * a - delta**2)
    if loss == "cauchy":
        return delta**2 * xp.log1p((res / delta) ** 2)
    return res**2


def irls_weights(xp, res, loss: str, delta):
    """``omega = rho'(r) / (2 r)``, the weights of ``rho``'s quadratic majoriser at
    ``res`` (1 for ``"l2"``): a Gauss-Newton step that lowers the majoriser lowers the
    loss."""
    if loss == "huber":
        a = xp.abs(res)
        return xp.where(a <= delta, 1.0, delta / xp.maximum(a, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (res / delta) ** 2)
    return xp.ones_like(res)
