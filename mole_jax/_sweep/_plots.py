"""A sweep's plots (`plot_sweep`): each member's curves against depth or time
(``sweep_depth.png``), its metrics against the swept values (``sweep_metrics.png``)."""

import json
import math
import pathlib

import numpy as np

from .._plot import pyplot
from ._dataset import flat_members

#: Up to this many members, each curve is labelled in a legend; beyond it, curves are
#: coloured by a swept key's value, with a colour bar.
LEGEND_MAX_MEMBERS = 6
#: A colouring key with at most this many distinct values gets one colour per value.
DISCRETE_COLOURS = 8
#: At most this many members' curves are drawn (evenly picked); the metrics show all.
MAX_CURVES = 400

#: Per-member metrics of `plot_sweep`'s ``sweep_metrics.png``: variable, title, axis name.
_TRACKING_METRICS = (
    ("max_Rc_over_R", "borehole enlargement", "max Rc/R"),
    ("max_F_over_P", "lateral force needed", "max |F/P|"),
    ("rms_error", "tracking error", "RMS distance to plan"),
    ("total_work", "actuation work", "work"),
)
_OPEN_LOOP_METRICS = (
    ("final_x", "final depth", "x at the end"),
    ("final_y", "final drift", "y at the end"),
    ("final_theta_deg", "final inclination", "theta at the end"),
    ("total_work", "actuation work", "work"),
)


def _with_unit(name: str, unit: str | None) -> str:
    """``name [unit]``; dimensionless ("1") as ``[-]``, no unit as the bare name."""
    if not unit:
        return name
    return f"{name} [{'-' if unit == '1' else unit}]"


def _value_text(v, unit: str | None) -> str:
    v = v.item() if hasattr(v, "item") else v
    text = f"{v:.4g}" if isinstance(v, float) else str(v)
    return f"{text} {unit}" if unit and unit != "1" else text


def _log_spaced(v: np.ndarray) -> bool:
    """Positive values spanning a factor of 10 or more: shown on a log scale."""
    v = v[np.isfinite(v)]
    return v.size > 1 and bool(np.all(v > 0)) and v.max() / v.min() >= 10


def _numeric(v: np.ndarray) -> bool:
    return v.dtype.kind in "fiu"


#: A 1-2-5 tick closer than this factor to an end tick is left out (their labels would
#: overlap).
_END_CLEARANCE = 1.3


def log_ticks(lo: float, hi: float) -> list[float]:
    """Ticks of a log axis spanning ``lo`` to ``hi`` (> 0): both ends, so that each end
    of the axis is labelled whatever its value (30 and 300, not only the 50, 100 and 200
    between), and the 1, 2, 5 x 10^k between them (the decades alone over more than a few
    decades) that are not crowding an end."""
    lo, hi = sorted((float(lo), float(hi)))
    # Beyond a few decades, the decades alone (1-2-5 ticks would crowd the labels).
    mantissas = (1.0, 2.0, 5.0) if hi / lo <= 10**2.5 else (1.0,)
    inner = [
        m * 10.0**k
        for k in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
        for m in mantissas
    ]
    inner = [v for v in inner if lo * _END_CLEARANCE <= v <= hi / _END_CLEARANCE]
    return sorted({lo, *inner, hi}) if hi > lo else [lo]


def _plain_log_ticks(axis, lo: float, hi: float) -> None:
    """Label a log ``axis`` spanning ``lo`` to ``hi`` at `log_ticks`, as plain numbers
    (30, 100, 0.5), with no labels between."""
    import matplotlib.ticker as mticker

    axis.set_major_locator(mticker.FixedLocator(log_ticks(lo, hi)))
    axis.set_major_formatter(mticker.FuncFormatter(lambda v, _: f"{v:.4g}"))
    axis.set_minor_formatter(mticker.NullFormatter())


def _sci(a, axis: str) -> None:
    """Scientific tick labels with one shared exponent where values are tiny or huge."""
    a.ticklabel_format(axis=axis, style="sci", scilimits=(-3, 4), useMathText=True)


class _Colouring:
    """Colours members by one swept key's value: one colour per distinct value if there
    are few (or they are not numbers), else a continuous map, log-scaled where the values
    span a decade or more."""

    def __init__(self, plt, values: np.ndarray, key: str, unit: str | None):
        import matplotlib.colors as mcolors

        self.key = key
        self.label = _with_unit(key, unit)
        self.ticks = None
        numeric = _numeric(values)
        v = values.astype(float) if numeric else None
        distinct = np.unique(v[np.isfinite(v)]) if numeric else None
        if numeric and distinct.size > DISCRETE_COLOURS:
            lo, hi = float(distinct[0]), float(distinct[-1])
            self.norm = (mcolors.LogNorm if _log_spaced(v) else mcolors.Normalize)(lo, hi)
            self.cmap = plt.get_cmap("viridis")
            self.index = v
            return
        # Few values (or not numbers): one colour each, named on the bar (a continuous
        # bar would label round numbers between them instead).
        if numeric:
            names = [f"{x:.4g}" for x in distinct]
            self.index = np.searchsorted(distinct, v).astype(float)
        else:
            names = list(dict.fromkeys(str(x) for x in values))
            self.index = np.array([names.index(str(x)) for x in values], dtype=float)
        self.cmap = plt.get_cmap("viridis", len(names))
        self.norm = mcolors.BoundaryNorm(np.arange(len(names) + 1) - 0.5, len(names))
        self.ticks = (np.arange(len(names)), names)

    def colour(self, i: int):
        return self.cmap(self.norm(self.index[i]))

    def colorbar(self, fig, ax) -> None:
        import matplotlib.cm as cm
        import matplotlib.colors as mcolors

        sm = cm.ScalarMappable(norm=self.norm, cmap=self.cmap)
        bar = fig.colorbar(sm, ax=ax, label=self.label, shrink=0.9, pad=0.01)
        if self.ticks is not None:
            bar.set_ticks(self.ticks[0], labels=self.ticks[1])
        elif isinstance(self.norm, mcolors.LogNorm):
            _plain_log_ticks(bar.ax.yaxis, self.norm.vmin, self.norm.vmax)


def plot_sweep(ds, out: str | pathlib.Path) -> list[str]:
    """Write ``sweep_depth.png`` and ``sweep_metrics.png`` for a sweep into folder ``out``.

    ``sweep_depth.png``: each member's borehole ratio Rc/R, force ratio F/P and path
    (tracking; against depth x) or depth, drift and inclination (open loop; against time).
    Up to `LEGEND_MAX_MEMBERS` members are named in a legend; more are coloured by the
    first swept key that varies, with a colour bar. ``sweep_metrics.png``: per-member
    metrics against each swept key, one line per combination of the other keys. Swept
    axes carry the unit in their coordinate's ``units`` attribute. ``ds`` is the
    `xarray.Dataset` of `mole_jax.sweep`. Returns the file names.
    """
    plt = pyplot()
    out = pathlib.Path(out)
    keys = json.loads(ds.attrs["swept_keys"])
    units = {k: ds[k].attrs.get("units") for k in keys}
    f = flat_members(ds)
    n = f.sizes["member"]
    values = {k: np.asarray(f[k].values) for k in keys}
    ok = np.asarray(f["status"].values) == "ok"
    tracking = bool(np.any(np.isfinite(np.asarray(f["Rc_over_R"].values, dtype=float))))

    varying = [k for k in keys if len(set(map(str, values[k]))) > 1] or keys
    colour_key = varying[0]
    colouring = _Colouring(plt, values[colour_key], colour_key, units[colour_key])
    failed = f"; {n - int(ok.sum())} failed (not drawn)" if not ok.all() else ""
    aligned = " (zip: values aligned)" if ds.attrs.get("sweep_mode") == "zip" else ""
    header = f"sweep of {n} member{'s' if n != 1 else ''} over {', '.join(keys)}{aligned}{failed}"

    _plot_sweep_curves(
        plt, f, out / "sweep_depth.png", keys, units, values, ok, tracking, colouring, header
    )
    _plot_sweep_metrics(
        plt, f, out / "sweep_metrics.png", keys, units, values, ok, tracking, header
    )
    return ["sweep_depth.png", "sweep_metrics.png"]


def _plot_sweep_curves(plt, f, path, keys, units, values, ok, tracking, colouring, header):
    n = f.sizes["member"]
    members = np.flatnonzero(ok)
    if members.size > MAX_CURVES:
        members = members[np.linspace(0, members.size - 1, MAX_CURVES).round().astype(int)]
    legend = n <= LEGEND_MAX_MEMBERS
    lw, alpha = (1.6, 1.0) if legend else ((1.0, 0.8) if members.size <= 40 else (0.7, 0.5))
    fig, ax = plt.subplots(1, 3, figsize=(15, 5.2), layout="constrained")
    x = f["x"].values
    if tracking:
        panel_xy = [(f["Rc_over_R"].values, x), (f["F_over_P"].values, x), (f["y"].values, x)]
    else:
        t = f["t"].values
        panel_xy = [(t, x), (t, f["y"].values), (t, np.rad2deg(f["theta"].values))]
    if legend:
        for j, i in enumerate(members):
            label = ", ".join(f"{k} = {_value_text(values[k][i], units[k])}" for k in keys)
            for a, (u, v) in zip(ax, panel_xy, strict=True):
                a.plot(u[i], v[i], color=f"C{j}", lw=lw, alpha=alpha, label=label)
            if tracking:
                ax[2].plot(
                    f["y_ref"].values[i],
                    f["x_ref"].values[i],
                    color=f"C{j}",
                    lw=1,
                    ls="--",
                    alpha=0.7,
                )
    else:
        # Many members: one collection of curves a panel (hundreds of separate lines
        # are slow to draw).
        colours = [colouring.colour(i) for i in members]
        for a, (u, v) in zip(ax, panel_xy, strict=True):
            curves = [np.column_stack([u[i], v[i]]) for i in members]
            _add_curves(a, curves, colours, lw, alpha)
    if tracking:
        panels = [
            ("borehole enlargement", "borehole ratio Rc/R [-]", "depth x [m]"),
            ("lateral force over thrust", "force ratio F/P [-]", "depth x [m]"),
            ("path (horizontal exaggerated)", "horizontal y [m]", "depth x [m]"),
        ]
        for a in ax:
            a.invert_yaxis()
    else:
        panels = [
            ("depth", "time t [s]", "depth x [m]"),
            ("horizontal drift", "time t [s]", "horizontal y [m]"),
            ("inclination", "time t [s]", "inclination theta [deg]"),
        ]
    for a, (title, xl, yl) in zip(ax, panels, strict=True):
        a.set_title(title)
        a.set_xlabel(xl)
        a.set_ylabel(yl)
        a.grid(alpha=0.3)
        _sci(a, "x")
        _sci(a, "y")
    if legend and members.size:
        ax[0].legend(fontsize=8, loc="best")
        if tracking:
            ax[2].plot([], [], "k--", lw=1, label="planned (dashed)")
            ax[2].legend(handles=ax[2].get_lines()[-1:], fontsize=8, loc="best")
    elif not legend:
        colouring.colorbar(fig, ax)
    drawn = f" ({members.size} drawn)" if members.size < int(ok.sum()) else ""
    if not legend:
        others = [k for k in keys if k != colouring.key]
        drawn += f"; colour: {colouring.label}" + (
            f"; curves of one colour differ in {', '.join(others)}" if others else ""
        )
    fig.suptitle(header + drawn)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _add_curves(ax, curves: list[np.ndarray], colours: list, lw: float, alpha: float) -> None:
    """Draw ``curves`` (each ``(n, 2)``: x, y) on ``ax`` as one `LineCollection`, broken
    where a point is not finite, as `Axes.plot` breaks a line there."""
    from matplotlib.collections import LineCollection

    segments, seg_colours = [], []
    for c, colour in zip(curves, colours, strict=True):
        finite = np.isfinite(c).all(axis=1)
        if finite.all():
            segments.append(c)
            seg_colours.append(colour)
            continue
        rows = np.flatnonzero(finite)
        for run in np.split(rows, np.flatnonzero(np.diff(rows) > 1) + 1):
            if run.size > 1:  # a lone point draws nothing, as in a plotted line
                segments.append(c[run])
                seg_colours.append(colour)
    ax.add_collection(LineCollection(segments, colors=seg_colours, linewidths=lw, alpha=alpha))
    ax.autoscale_view()


def drawn_metric(f, name: str, ok: np.ndarray) -> np.ndarray:
    """Metric ``name`` of every member of ``f`` as `plot_sweep` draws it: NaN (not drawn)
    for failed members (not ``ok``), whatever their store holds."""
    return np.where(ok, np.asarray(f[name].values, dtype=float), np.nan)


def _plot_sweep_metrics(plt, f, path, keys, units, values, ok, tracking, header):
    metrics = _TRACKING_METRICS if tracking else _OPEN_LOOP_METRICS
    fig, ax = plt.subplots(
        len(keys),
        len(metrics),
        figsize=(4.2 * len(metrics), 3.6 * len(keys) + 0.6),
        layout="constrained",
        squeeze=False,
    )
    n = f.sizes["member"]
    zipped = "member" in f.indexes and f["status"].dims == ("member",) and len(keys) > 1
    for r, k in enumerate(keys):
        xs = values[k]
        numeric = _numeric(xs)
        if numeric:
            xv = xs.astype(float)
        else:
            names = list(dict.fromkeys(str(v) for v in xs))
            xv = np.array([names.index(str(v)) for v in xs], dtype=float)
        # One line per combination of the other keys' values (all members alike in zip
        # mode, where the keys vary together).
        others = [o for o in keys if o != k]
        if zipped or not others:
            groups = {"": np.arange(n)}
        else:
            groups = {}
            for i in range(n):
                g = ", ".join(f"{o} = {_value_text(values[o][i], units[o])}" for o in others)
                groups.setdefault(g, []).append(i)
        colouring = None
        if len(groups) > LEGEND_MAX_MEMBERS:
            o = others[0]
            colouring = _Colouring(plt, values[o], o, units[o])
        for c, (m, title, name) in enumerate(metrics):
            a = ax[r, c]
            y = drawn_metric(f, m, ok)
            for gi, (g, idx) in enumerate(groups.items()):
                idx = np.asarray(idx)
                idx = idx[np.argsort(xv[idx], kind="stable")]
                if colouring is not None:
                    style = dict(color=colouring.colour(idx[0]), lw=0.9, ms=3, alpha=0.8)
                else:
                    # Earlier lines get bigger markers: where lines coincide (a metric
                    # the other keys do not change), every colour still shows.
                    ms = 5 + 4 * (len(groups) - 1 - gi) / max(len(groups) - 1, 1)
                    style = dict(color=f"C{gi}", lw=1.3, ms=ms, label=g or None)
                a.plot(xv[idx], y[idx], "o-", **style)
            if numeric and _log_spaced(xv):
                a.set_xscale("log")
                finite = xv[np.isfinite(xv)]
                _plain_log_ticks(a.xaxis, finite.min(), finite.max())
            elif numeric:
                _sci(a, "x")
            _sci(a, "y")
            if not numeric:
                a.set_xticks(np.arange(len(names)), names, rotation=30, fontsize=7)
            a.set_title(title)
            a.set_xlabel(_with_unit(k, units[k]))
            a.set_ylabel(_with_unit(name, f[m].attrs.get("units")))
            a.grid(alpha=0.3)
        if colouring is not None:
            colouring.colorbar(fig, ax[r, :])
        elif len(groups) > 1:
            ax[r, 0].legend(fontsize=7, loc="best")
    fig.suptitle(header + "; per-member metrics against each swept key")
    fig.savefig(path, dpi=110)
    plt.close(fig)
