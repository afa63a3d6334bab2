"""The posterior's draws and diagnostics (`Posterior`), its summary for ``fit.json`` and
its netCDF file (``posterior.nc``, ArviZ's layout)."""

import dataclasses
import datetime
import json
import math
import os
import pathlib

import numpy as np


@dataclasses.dataclass
class Posterior:
    """Posterior draws of the free parameters (`sample_posterior`). Natural units (SI).

    - `names`, `units`: per free component; `samples`: ``(chains, draws, params)``;
      `unconstrained`: the same draws in the sampler's ``u`` (`_transforms`).
    - `sample_stats`: per draw ``(chains, draws)``: ``lp`` (log density in ``z``, up
      to a constant), ``diverging``, ``acceptance_rate``, ``energy``, ``n_steps``
      (gradient evaluations), ``tree_depth``, ``step_size``.
    - `rhat`, `ess_bulk`, `ess_tail`: by name; `divergences`, `acceptance_rate` (mean),
      `step_size` (per chain), `tree_depth_hits` (draws at `max_tree_depth`).
    - `noise`: per reference, per channel, ``sigma`` in channel units and whether it was
      estimated; `weights`: ``w_r``; `priors`: a description per parameter.
    - `p_start`, `settings`, `wall_time_s` (``{"compile", "warmup", "sampling",
      "total"}``, s), `warnings`.
    """

    names: list[str]
    units: list[str]
    samples: np.ndarray
    unconstrained: np.ndarray
    sample_stats: dict[str, np.ndarray]
    rhat: dict[str, float]
    ess_bulk: dict[str, float]
    ess_tail: dict[str, float]
    divergences: int
    acceptance_rate: float
    step_size: list[float]
    tree_depth_hits: int
    noise: dict
    weights: dict
    priors: dict[str, str]
    p_start: np.ndarray
    settings: dict
    wall_time_s: dict
    warnings: list[str]

    @property
    def mean(self) -> np.ndarray:
        return self.samples.reshape(-1, len(self.names)).mean(axis=0)

    @property
    def sd(self) -> np.ndarray:
        return self.samples.reshape(-1, len(self.names)).std(axis=0, ddof=1)

    def summary(self) -> dict:
        """For ``fit.json``: per parameter mean, sd, 5/50/95 % quantiles, R-hat, bulk and
        tail ESS, units; the sampler's diagnostics, noise scales and priors."""
        flat = self.samples.reshape(-1, len(self.names))
        q = np.quantile(flat, [0.05, 0.5, 0.95], axis=0)
        params = {
            n: {
                "mean": float(flat[:, j].mean()),
                "sd": float(flat[:, j].std(ddof=1)),
                "q05": float(q[0, j]),
                "q50": float(q[1, j]),
                "q95": float(q[2, j]),
                "rhat": _finite_or_none(self.rhat[n]),
                "ess_bulk": _finite_or_none(self.ess_bulk[n]),
                "ess_tail": _finite_or_none(self.ess_tail[n]),
                "units": self.units[j],
            }
            for j, n in enumerate(self.names)
        }
        return {
            "parameters": params,
            "divergences": self.divergences,
            "acceptance_rate": self.acceptance_rate,
            "step_size": self.step_size,
            "tree_depth_hits": self.tree_depth_hits,
            "noise": self.noise,
            "weights": self.weights,
            "priors": self.priors,
            "settings": self.settings,
            "wall_time_s": self.wall_time_s,
            "warnings": self.warnings,
        }

    def to_datatree(self):
        """An `xarray.DataTree` in ArviZ's layout: groups ``posterior`` (natural units;
        one variable per parameter, ``units`` attribute), ``unconstrained_posterior``
        and ``sample_stats``; the description (priors, noise, weights, settings,
        diagnostics) in the attributes of the root and of ``posterior``."""
        import xarray as xr

        chains, draws, _ = self.samples.shape
        coords = {"chain": np.arange(chains), "draw": np.arange(draws)}
        dims = ("chain", "draw")
        post = xr.Dataset(
            {
                n: (dims, self.samples[..., j], {"units": self.units[j], "prior": self.priors[n]})
                for j, n in enumerate(self.names)
            },
            coords=coords,
        )
        unc = xr.Dataset(
            {n: (dims, self.unconstrained[..., j]) for j, n in enumerate(self.names)},
            coords=coords,
            attrs={"description": "the sampler's unconstrained u (mole_jax _transforms)"},
        )
        stats = xr.Dataset({k: (dims, v) for k, v in self.sample_stats.items()}, coords=coords)
        stats["lp"].attrs["description"] = "log posterior density in the whitened z, + const"
        stats["n_steps"].attrs["description"] = "leapfrog steps (gradient evaluations)"
        attrs = {
            "created_at": datetime.datetime.now(datetime.UTC).isoformat(),
            "inference_library": "blackjax",
            "inference_library_version": _version("blackjax"),
            "creator": "mole_jax",
            "creator_version": _version("mole_jax"),
            "sampler": "NUTS, Stan windowed warmup (diagonal metric in the Laplace-whitened z)",
            "likelihood": (
                "Gaussian per (reference, channel), sigma in channel units, held fixed; "
                "log L = sum_r w_r sum -1/2 ((model - data)/sigma)^2 over the used values"
            ),
            "units": "SI (m, kg, s, N, rad); each variable's units attribute",
            "priors": json.dumps(self.priors),
            "noise": json.dumps(self.noise),
            "weights": json.dumps(self.weights),
            "settings": json.dumps(self.settings),
            "p_start": json.dumps(dict(zip(self.names, map(float, self.p_start), strict=True))),
            "diagnostics": json.dumps(
                {
                    k: v
                    for k, v in self.summary().items()
                    if k
                    in (
                        "parameters",
                        "divergences",
                        "acceptance_rate",
                        "step_size",
                        "tree_depth_hits",
                    )
                }
            ),
            "wall_time_s": json.dumps(self.wall_time_s),
            "warnings": json.dumps(self.warnings),
        }
        post.attrs.update(attrs)
        return xr.DataTree.from_dict(
            {
                "/": xr.Dataset(attrs=attrs),
                "posterior": post,
                "unconstrained_posterior": unc,
                "sample_stats": stats,
            }
        )

    def write(self, path: str | pathlib.Path) -> pathlib.Path:
        """Write `to_datatree` as netCDF-4 (``posterior.nc``), atomically: a temporary
        file beside ``path``, then a rename. Read it with ``arviz.from_netcdf(path)`` or
        ``xarray.open_datatree(path)``."""
        path = pathlib.Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            self.to_datatree().to_netcdf(tmp, engine="h5netcdf")
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path

    def corner_plot(
        self, path: str | pathlib.Path, *, covariance=None, center=None, max_points: int = 2000
    ) -> pathlib.Path:
        """A corner plot (``posterior_corner.png``): marginal histograms on the diagonal,
        the draws' scatter with 1 and 2 sigma contours of the Gauss-Newton approximation
        below (if `covariance`, natural units, ``(params, params)``, is given; centred on
        `center`, default `p_start`), the posterior correlation above. Units in the
        labels."""
        from ._plot import corner_plot

        return corner_plot(self, path, covariance=covariance, center=center, max_points=max_points)


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _version(package: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return "unknown"
