"""The posterior's corner plot (`Posterior.corner_plot`)."""

import math
import pathlib

import numpy as np


def corner_plot(
    post, path: str | pathlib.Path, *, covariance=None, center=None, max_points: int = 2000
) -> pathlib.Path:
    """A corner plot: marginal histograms on the diagonal, the draws' scatter with
    1 and 2 sigma contours of the Gauss-Newton approximation below (if `covariance`,
    natural units, ``(params, params)``, is given; centred on `center`, default
    `p_start`), the posterior correlation above. Units in the labels."""
    from ..._plot import pyplot

    plt = pyplot()
    n = len(post.names)
    flat = post.samples.reshape(-1, n)
    rng = np.random.default_rng(0)
    pick = rng.choice(flat.shape[0], min(max_points, flat.shape[0]), replace=False)
    centre = np.asarray(post.p_start if center is None else center, dtype=float)
    cov = None if covariance is None else np.asarray(covariance, dtype=float)
    size = max(2.2 * n, 4.0)
    fig, ax = plt.subplots(n, n, figsize=(size, size), squeeze=False, layout="constrained")
    labels = [
        f"{nm} [{u}]" if u and u != "1" else nm
        for nm, u in zip(post.names, post.units, strict=True)
    ]
    corr = np.corrcoef(flat.T) if n > 1 else np.ones((1, 1))
    bins = int(np.clip(np.sqrt(flat.shape[0]), 10, 40))
    for i in range(n):
        for j in range(n):
            a = ax[i, j]
            if j > i:
                a.axis("off")
                a.text(
                    0.5,
                    0.5,
                    f"r = {corr[i, j]:+.2f}",
                    ha="center",
                    va="center",
                    transform=a.transAxes,
                    fontsize=9,
                    color="0.3",
                )
                continue
            if i == j:
                a.hist(
                    flat[:, j], bins=bins, density=True, color="C0", alpha=0.6, label="posterior"
                )
                if cov is not None and cov[j, j] > 0:
                    sd = math.sqrt(cov[j, j])
                    x = np.linspace(*a.get_xlim(), 200)
                    g = np.exp(-0.5 * ((x - centre[j]) / sd) ** 2) / (sd * math.sqrt(2 * math.pi))
                    a.plot(x, g, "C1", lw=1.3, label="Gauss-Newton")
                a.set_yticks([])
            else:
                a.plot(flat[pick, j], flat[pick, i], ".", ms=2, color="C0", alpha=0.3)
                if cov is not None:
                    _ellipses(a, centre[[j, i]], cov[np.ix_([j, i], [j, i])])
            a.ticklabel_format(style="sci", scilimits=(-3, 4), useMathText=True, useOffset=False)
            a.tick_params(labelsize=7, labelbottom=i == n - 1, labelleft=j == 0 and i > 0)
            if i == n - 1:
                a.set_xlabel(labels[j], fontsize=8)
            if j == 0 and i > 0:
                a.set_ylabel(labels[i], fontsize=8)
    if cov is not None:
        ax[0, 0].legend(fontsize=7, loc="upper left")
    chains, draws, _ = post.samples.shape
    fig.suptitle(
        f"posterior: {chains} chains x {draws} draws (NUTS), {post.divergences} divergences"
        + ("\norange: Gauss-Newton, 1 and 2 sigma" if cov is not None else ""),
        fontsize=9,
    )
    path = pathlib.Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _ellipses(a, mean, cov2) -> None:
    """1 and 2 sigma contours (39 % and 86 % in two dimensions) of a normal."""
    lam, vec = np.linalg.eigh(cov2)
    t = np.linspace(0.0, 2 * math.pi, 120)
    circle = np.stack([np.cos(t), np.sin(t)])
    for k, style in ((1.0, "-"), (2.0, "--")):
        pts = mean[:, None] + vec @ (k * np.sqrt(np.maximum(lam, 0.0))[:, None] * circle)
        a.plot(pts[0], pts[1], style, color="C1", lw=1.1)
