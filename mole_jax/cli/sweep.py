"""``mole-jax sweep SWEEP.toml [--out DIR] [--force] [--quiet]``: a batched sweep."""

import argparse
import pathlib
import sys

from ._output import add_output_arguments, resolve_output

_HELP = """\
Run a parametric sweep: every member in one batched, jitted computation (chunked, and
sharded over all JAX devices). SWEEP.toml is a run configuration (docs/configuration.md;
inline tables, or base = "run.toml" relative to the sweep file, inline tables overriding
it) plus a [sweep] table:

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

#: Members' plan warnings shown after the sweep (the rest are in sweep.nc).
_SHOWN_WARNINGS = 3
#: Members are validated as arrays (about 0.06 s for 10,000 once warm): the phase shows
#: from this many.
_SHOW_VALIDATION = 200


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
    add_output_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from .._plot import plot_sweep
    from .._progress import QuietProgressMeter
    from .._sweep import load_sweep, prepare, write_netcdf, write_summary_csv

    output = resolve_output(args, "sweep")
    meter = output.meter
    spec = load_sweep(args.sweep_file)
    validating = meter if spec.size >= _SHOW_VALIDATION else QuietProgressMeter()
    with validating.phase(f"validating {spec.size} members of {args.sweep_file}"):
        sw = prepare(spec)
    if not args.quiet:
        mb = sw.bytes_per_member / 1e6
        print(
            f"sweep: {sw.size} members ({spec.mode}: {', '.join(spec.axes)}), "
            f"{sw.num_save} saved states each, {sw.num_chunks} chunk(s) of {sw.chunk_size} "
            f"on {len(sw.devices)} device(s); {mb:.3g} MB of saved arrays per member"
        )
    ds = sw.run(progress=meter)
    with output.stage() as stage:
        engine = write_netcdf(ds, stage / "sweep.nc")
        write_summary_csv(ds, stage / "summary.csv")
        plot_sweep(ds, stage)

    failed = int(ds.attrs["num_failed"])
    mem = json.loads(ds.attrs["memory"])
    timing = json.loads(ds.attrs["timing"])
    print(
        f"wrote {output.path}/ (sweep.nc [{engine}], summary.csv, sweep_depth.png, "
        f"sweep_metrics.png)"
    )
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
    _print_warnings(ds)
    return 0


def _member_label(ds, flat, i: int, keys: list[str]) -> str:
    """``plan.radius = 100 m, robot.a_over_b = 0.5``: member ``i``'s swept values."""
    parts = []
    for k in keys:
        v = flat[k].values[i]
        v = v.item() if hasattr(v, "item") else v
        unit = ds[k].attrs.get("units")
        unit = f" {unit}" if unit and unit != "1" else ""
        parts.append(f"{k} = {v:.4g}{unit}" if isinstance(v, float) else f"{k} = {v}")
    return ", ".join(parts)


def _print_warnings(ds) -> None:
    """``warning: N member(s) ...`` on stderr, with the first few members' warnings."""
    if "warnings" not in ds.variables:
        return
    import json

    from .._sweep import flat_members

    flat = flat_members(ds)
    texts = [str(w) for w in flat["warnings"].values]
    hit = [i for i, w in enumerate(texts) if w]
    if not hit:
        return
    keys = json.loads(ds.attrs["swept_keys"])
    more = f"; the first {_SHOWN_WARNINGS}" if len(hit) > _SHOWN_WARNINGS else ""
    print(
        f"warning: {len(hit)} member(s) of {len(texts)} have plan warnings (all in "
        f"sweep.nc, variable 'warnings'){more}:",
        file=sys.stderr,
    )
    for i in hit[:_SHOWN_WARNINGS]:
        print(f"  {_member_label(ds, flat, i, keys)}: {texts[i]}", file=sys.stderr)
