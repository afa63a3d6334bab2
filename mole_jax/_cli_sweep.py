"""``mole-jax sweep SWEEP.toml [--out DIR]``."""

import argparse
import pathlib

_HELP = """\
Run a parametric sweep: every member in one batched, jitted computation (chunked, and
sharded over all JAX devices). SWEEP.toml is a run configuration (INTERFACE.md; inline
tables, or base = "run.toml" relative to the sweep file, inline tables overriding it)
plus a [sweep] table:

    [sweep]
    mode = "grid"                          # "grid" (Cartesian product) | "zip" (aligned)
    "plan.radius" = [30.0, 100.0, 300.0]   # dotted key -> list of values
    "robot.a_over_b" = [0.25, 1.0, 4.0]
    # "soil.k1" = [[1.0, 100.0, 1.0]]      # list keys take a list of lists
    # num_save = 201                       # saved states per member (all members alike)
    # chunk_size = 256                     # members per compiled batch

Members that last different times save at t = progress * duration (progress 0..1), so
all share the progress axis; t, the planned arc length s_ref and planned depth x_ref are
variables on it. Writes into --out: sweep.nc (xarray Dataset: one dimension per swept
key, plus progress), summary.csv (one row per member: its swept values, then
final_x, final_y, final_theta, max_Rc_over_R, max_F_over_P, rms_error, max_P, work,
status, ...), sweep_depth.png (Rc/R and F/P against depth per member) and
sweep_metrics.png (metrics against the swept values). A member whose solver fails does
not fail the others; its status says why.
"""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a parametric sweep (batched with vmap) from a sweep file",
        description=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "sweep_file",
        type=pathlib.Path,
        metavar="SWEEP.toml",
        help="run configuration plus a [sweep] table",
    )
    p.add_argument(
        "--out",
        type=pathlib.Path,
        metavar="DIR",
        help="output folder (default: a new folder under ./mole-out/)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from ._io import atomic_dir, default_out_dir
    from ._progress import phase
    from ._sweep import (
        ProgressBar,
        _member_values,
        load_sweep,
        prepare,
        write_netcdf,
        write_summary_csv,
    )

    spec = load_sweep(args.sweep_file)
    n = len(_member_values(spec))
    # Validation takes ~15 ms per member (one load_run each): show it only when it shows.
    with phase(f"validating {n} members of {args.sweep_file}", quiet=args.quiet or n < 200):
        sw = prepare(spec)
    if not args.quiet:
        mb = sw.bytes_per_member / 1e6
        print(
            f"sweep: {sw.size} members ({spec.mode}: {', '.join(spec.axes)}), "
            f"{sw.num_save} saved states each, {sw.num_chunks} chunk(s) of {sw.chunk_size} "
            f"on {len(sw.devices)} device(s); {mb:.3g} MB of saved arrays per member"
        )
    ds = sw.run(None if args.quiet else ProgressBar())
    out = args.out or default_out_dir("sweep")
    with phase(f"writing {out}", quiet=args.quiet), atomic_dir(out) as stage:
        engine = write_netcdf(ds, stage / "sweep.nc")
        write_summary_csv(ds, stage / "summary.csv")
        plot_sweep(ds, stage)
    failed = int(ds.attrs["num_failed"])
    mem = json.loads(ds.attrs["memory"])
    timing = json.loads(ds.attrs["timing"])
    print(f"wrote {out}/ (sweep.nc [{engine}], summary.csv, sweep_depth.png, sweep_metrics.png)")
    print(
        f"  {sw.size} members, {failed} failed; {timing['run_s']:.2f} s run + "
        f"{timing['compile_s']:.1f} s compile; {mem['bytes_per_member'] / 1e3:.1f} kB saved "
        f"per member"
        + (
            f", XLA peak ~{mem['xla_peak_bytes_per_member'] / 1e3:.1f} kB per member"
            if mem.get("xla_peak_bytes_per_member")
            else ""
        )
    )
    return 0


def _label(ds, i) -> str:
    import json

    keys = json.loads(ds.attrs["swept_keys"])
    parts = []
    for k in keys:
        v = ds[k].values[i]
        v = v.item() if hasattr(v, "item") else v
        parts.append(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}")
    return ", ".join(parts)


def plot_sweep(ds, out: pathlib.Path, max_lines: int = 12) -> None:
    """``sweep_depth.png`` (Rc/R, F/P against depth per member; at most ``max_lines``
    members, evenly picked) and ``sweep_metrics.png`` (metrics against swept values)."""
    import json

    import numpy as np

    from ._plot import _mpl
    from ._sweep import flat_members

    plt = _mpl()
    f = flat_members(ds)
    n = f.sizes["member"]
    pick = np.unique(np.linspace(0, n - 1, min(n, max_lines)).round().astype(int))
    tracking = bool(np.any(np.isfinite(f["Rc_over_R"].values)))
    fig, ax = plt.subplots(1, 3, figsize=(15, 5), layout="constrained")
    for i in pick:
        x = f["x"].values[i]
        lab = _label(f, i)
        if tracking:
            ax[0].plot(f["Rc_over_R"].values[i], x, label=lab)
            ax[1].plot(f["F_over_P"].values[i], x, label=lab)
            ax[2].plot(f["y"].values[i], x, label=lab)
        else:
            t = f["t"].values[i]
            ax[0].plot(t, x, label=lab)
            ax[1].plot(t, f["y"].values[i], label=lab)
            ax[2].plot(t, np.rad2deg(f["theta"].values[i]), label=lab)
    if tracking:
        labels = [
            ("borehole ratio Rc/R [-]", "depth x [m]"),
            ("force ratio F/P [-]", "depth x [m]"),
            ("horizontal y [m]", "depth x [m]"),
        ]
        for a in ax:
            a.invert_yaxis()
    else:
        labels = [
            ("time t [s]", "depth x [m]"),
            ("time t [s]", "horizontal y [m]"),
            ("time t [s]", "inclination theta [deg]"),
        ]
    for a, (xl, yl) in zip(ax, labels, strict=True):
        a.set_xlabel(xl)
        a.set_ylabel(yl)
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    if n > len(pick):
        fig.suptitle(f"{len(pick)} of {n} members")
    fig.savefig(out / "sweep_depth.png", dpi=110)
    plt.close(fig)

    keys = json.loads(ds.attrs["swept_keys"])
    metrics = [
        ("max_Rc_over_R", "max Rc/R [-]"),
        ("max_F_over_P", "max |F/P| [-]"),
        ("rms_error", "RMS tracking error [m]"),
        ("total_work", "work [J]"),
    ]
    if not tracking:
        metrics = [
            ("final_x", "final depth x [m]"),
            ("final_y", "final y [m]"),
            ("final_theta_deg", "final theta [deg]"),
            ("total_work", "work [J]"),
        ]
    fig, ax = plt.subplots(
        len(keys), 4, figsize=(16, 3.6 * len(keys)), layout="constrained", squeeze=False
    )
    for r, k in enumerate(keys):
        xs = f[k].values
        numeric = xs.dtype.kind in "fi"
        for c, (m, ml) in enumerate(metrics):
            a = ax[r, c]
            xv = xs if numeric else np.arange(n)
            a.plot(xv, f[m].values, "o", ms=4)
            if not numeric:
                a.set_xticks(np.arange(n), [str(v) for v in xs], rotation=30, fontsize=7)
            a.set_xlabel(k)
            a.set_ylabel(ml)
            a.grid(alpha=0.3)
    fig.savefig(out / "sweep_metrics.png", dpi=110)
    plt.close(fig)
