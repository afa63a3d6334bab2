"""A sweep's results: the `xarray.Dataset`, ``summary.csv`` rows, netCDF."""

import json
import math
import pathlib
import warnings

import numpy as np

from .._config import BY_NAME
from .._outputs import EXTRA_COLUMNS, TRAJECTORY_COLUMNS, UNITS
from .._run import metrics

#: Per-member summary variables (no progress axis) and their units.
SUMMARY_UNITS = {
    "final_x": "m",
    "final_y": "m",
    "final_theta": "rad",
    "final_theta_deg": "deg",
    "max_Rc_over_R": "1",
    "mean_Rc_over_R": "1",
    "max_F_over_P": "1",
    "max_FM_over_P": "1",
    "rms_error": "m",
    "max_error": "m",
    "max_P": "N",
    "max_F": "N",
    "max_M": "N m",
    "total_work": "J",
    "total_dissipation": "J",
    "duration": "s",
    "path_length": "m",
    "num_steps": "1",
}
#: Per-member variables a failed member keeps: what it was asked to do and how many steps
#: its solver took (how far a step budget got it). Every other summary variable is a
#: result, NaN for a member whose status is not "ok" however much of its trajectory was
#: computed: a partial trajectory's maximum or mean is not the member's, and one rule for
#: every column and plot is what a reader can rely on.
KEPT_WHEN_FAILED = ("duration", "path_length", "num_steps")
#: Summary variables named apart from the trajectory columns they total (``work``).
_SUMMARY_SOURCE = {"total_work": "work", "total_dissipation": "dissipation"}
#: Columns of ``summary.csv`` after the swept values (docs/sweeps.md; then more).
SUMMARY_CSV_COLUMNS = (
    "final_x",
    "final_y",
    "final_theta",
    "max_Rc_over_R",
    "max_F_over_P",
    "rms_error",
    "max_P",
    "work",
    "status",
    "mean_Rc_over_R",
    "max_error",
    "max_F",
    "max_FM_over_P",
    "final_theta_deg",
    "duration",
    "num_steps",
)
COLUMNS = (*TRAJECTORY_COLUMNS, *EXTRA_COLUMNS)
_CSV_SOURCE = {"work": "total_work"}


def coordinate(values: list) -> np.ndarray:
    """A swept key's values as a coordinate: floats, else text (lists as JSON)."""
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=float)
    return np.asarray([v if isinstance(v, str) else json.dumps(v) for v in values], dtype=object)


def key_attrs(name: str) -> dict:
    """A swept key's coordinate attributes: its unit and meaning."""
    key = BY_NAME[name]
    return {"units": key.unit, "long_name": key.meaning}


def member_metrics(o: dict[str, np.ndarray]) -> dict[str, float]:
    """`mole_jax._run.metrics` of one member, NaN where undefined."""
    with np.errstate(all="ignore"):
        m = metrics(o)
    return {k: (np.nan if v is None else v) for k, v in m.items()}


def chunk_metrics(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """`member_metrics` of a block of members at once: each column ``(k, num_save)`` ->
    each metric ``(k,)`` (NaN where undefined); equal, member by member, to
    `member_metrics` (the same reductions, along the last axis)."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: open-loop members
        err = columns["tracking_error"]
        has_plan = np.any(np.isfinite(err), axis=-1)

        def finite_max(a):
            fin = np.isfinite(a)
            m = np.max(np.where(fin, a, -np.inf), axis=-1)
            return np.where(np.any(fin, axis=-1), m, np.nan)

        theta = columns["theta"][:, -1]
        return {
            "final_x": columns["x"][:, -1].astype(float),
            "final_y": columns["y"][:, -1].astype(float),
            "final_theta": theta.astype(float),
            "final_theta_deg": np.rad2deg(theta).astype(float),
            "max_Rc_over_R": finite_max(columns["Rc_over_R"]),
            "mean_Rc_over_R": np.where(has_plan, np.nanmean(columns["Rc_over_R"], axis=-1), np.nan),
            "max_F_over_P": finite_max(np.abs(columns["F_over_P"])),
            "max_FM_over_P": finite_max(np.abs(columns["FM_over_P"])),
            "rms_error": np.where(has_plan, np.sqrt(np.mean(err**2, axis=-1)), np.nan),
            "max_error": np.where(has_plan, np.max(err, axis=-1), np.nan),
            "max_P": np.max(columns["P"], axis=-1),
            "max_F": finite_max(np.abs(columns["F"])),
            "max_M": finite_max(np.abs(columns["M"])),
            "work": columns["work"][:, -1].astype(float),
            "dissipation": columns["dissipation"][:, -1].astype(float),
        }


def status_messages(result: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """Per member: ``"ok"``, or why the solve failed (object array of str)."""
    from .._simulate import result_message

    return np.asarray(
        [
            result_message(int(r)) if r != 0 else ("ok" if f else "non-finite state (NaN or inf)")
            for r, f in zip(result, finite, strict=True)
        ],
        dtype=object,
    )


def chunk_summaries(sw, index: np.ndarray, r) -> dict[str, np.ndarray]:
    """The per-member variables (`SUMMARY_UNITS`, ``status``, ``warnings``) of members
    ``index`` from their `ChunkResult` ``r``: each ``(len(index),)``."""
    cols = r.columns
    blocks = cols.num_blocks() if hasattr(cols, "num_blocks") else 1
    if blocks > 1:  # row by row reductions: block by block, without joining the columns
        parts = [chunk_metrics(cols.block(b)) for b in range(blocks)]
        m = {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}
    else:
        m = chunk_metrics(cols)
    out = {}
    for name in SUMMARY_UNITS:
        if name == "duration":
            v = np.asarray(sw.members.duration, dtype=float)[index]
        elif name == "path_length":
            v = np.asarray(sw.members.path_length, dtype=float)[index]
        elif name == "num_steps":
            v = np.asarray(r.num_steps, dtype=np.int64)
        else:
            v = np.asarray(m[_SUMMARY_SOURCE.get(name, name)], dtype=float)
        out[name] = v
    out["status"] = status_messages(r.result, r.finite)
    failed = out["status"] != "ok"
    if failed.any():
        for name in SUMMARY_UNITS:
            if name not in KEPT_WHEN_FAILED:
                out[name] = np.where(failed, np.nan, out[name])
    out["warnings"] = np.asarray(
        ["; ".join(sw.members.warnings[int(i)]) for i in index], dtype=object
    )
    return out


#: Per-member variables that are not numbers.
TEXT_VARIABLES = ("status", "warnings")


def variable_attrs(name: str) -> dict:
    """The attributes of a sweep variable (a trajectory column or a per-member one)."""
    if name in UNITS and name not in SUMMARY_UNITS:
        attrs = {"units": UNITS[name]}
        if name == "t":
            attrs["long_name"] = "time of each saved state, s (progress * duration)"
        return attrs
    if name in SUMMARY_UNITS:
        return {"units": SUMMARY_UNITS[name], "long_name": f"per member: {name}"}
    if name == "status":
        return {"long_name": "solver status: 'ok' or why the member failed"}
    if name == "warnings":
        return {"long_name": "per member: configuration warnings ('' where none)"}
    raise KeyError(name)


def member_layout(sw) -> tuple[list[str], tuple[int, ...], dict]:
    """The member dimensions, their shape and coordinates (with ``progress``): one
    dimension per swept key (grid) or one ``member`` dimension (zip)."""
    spec = sw.spec
    keys = list(spec.axes)
    if spec.mode == "grid":
        dims = keys
        shape = tuple(len(spec.axes[k]) for k in keys)
        coords = {k: (k, coordinate(spec.axes[k]), key_attrs(k)) for k in keys}
    else:
        dims = ["member"]
        shape = (sw.size,)
        coords = {"member": ("member", np.arange(sw.size))}
        coords.update({k: ("member", coordinate(spec.axes[k]), key_attrs(k)) for k in keys})
    coords["progress"] = (
        "progress",
        np.linspace(0.0, 1.0, sw.num_save),
        {
            "units": "1",
            "long_name": "fraction of the run's duration, t / t_end (each member saves at "
            "t = progress * duration)",
        },
    )
    return dims, shape, coords


def sweep_attrs(sw) -> dict:
    """The dataset attributes known before the sweep runs."""
    from .. import __version__

    spec = sw.spec
    return {
        "title": "mole_jax parametric sweep",
        "mole_jax_version": __version__,
        "configuration": json.dumps(sw.resolved_base),
        "sweep": spec.to_json(),
        "sweep_mode": spec.mode,
        "swept_keys": json.dumps(list(spec.axes)),
        "num_members": sw.size,
        "num_save": sw.num_save,
        "num_devices": len(sw.devices),
        "devices": json.dumps([str(d) for d in sw.devices]),
    }


def result_attrs(status, texts, memory: dict, timing: dict, lockstep: float) -> dict:
    """The dataset attributes known when the sweep has run, in the dataset's order
    (``status`` and ``texts``: each member's status and warnings; ``lockstep``:
    `lockstep_efficiency`)."""
    return {
        "num_failed": int(sum(s != "ok" for s in status)),
        "num_warnings": int(sum(bool(w) for w in texts)),
        "memory": json.dumps(memory),
        "bytes_per_member": memory["bytes_per_member"],
        "timing": json.dumps(timing),
        "lockstep_efficiency": lockstep,
        "alignment": "members share the progress axis (t / t_end); t, s_ref (planned arc "
        "length, m) and x_ref (planned depth, m) are variables on it",
        "units": "SI (m, kg, s, N, rad); DLS in deg/30 m",
    }


def dataset(sw, cols, summaries, memory, timing, *, summaries_only: bool = False):
    """The results of a finished `Sweep` as an `xarray.Dataset`, from every member's
    trajectory columns ``cols`` (name -> ``(members, num_save)``; ignored with
    ``summaries_only``) and per-member variables ``summaries`` (`chunk_summaries`)."""
    import xarray as xr

    dims, shape, coords = member_layout(sw)
    n = sw.num_save
    data = {}
    if summaries_only:
        del coords["progress"]
    else:
        for c in COLUMNS:
            data[c] = ([*dims, "progress"], cols[c].reshape(*shape, n), variable_attrs(c))
    for name in (*SUMMARY_UNITS, *TEXT_VARIABLES):
        data[name] = (dims, np.asarray(summaries[name]).reshape(shape), variable_attrs(name))
    attrs = sweep_attrs(sw)
    lockstep = lockstep_efficiency(summaries["num_steps"], sw.chunks(), sw.chunk_size)
    attrs.update(result_attrs(summaries["status"], summaries["warnings"], memory, timing, lockstep))
    return xr.Dataset(data, coords=coords, attrs=attrs)


def lockstep_efficiency(num_steps, chunks: list[np.ndarray], chunk_size: int) -> float:
    """Member steps over the steps the chunks cost: ``sum(num_steps) / sum over chunks of
    (max num_steps in the chunk * chunk_size)`` (members of a chunk step in lockstep, and a
    padded chunk costs a full one), 1 where every member takes as many steps."""
    num_steps = np.asarray(num_steps)
    cost = sum(int(np.max(num_steps[i], initial=0)) * chunk_size for i in chunks)
    return float(np.sum(num_steps) / cost) if cost else 1.0


def summary_rows(keys, values, per, start: int = 0) -> tuple[list[str], list[tuple]]:
    """Rows of ``summary.csv`` for a block of members from ``start``: ``values`` (swept
    key -> the block's values) and ``per`` (per-member variable -> the block's values)."""
    header = [*keys, *SUMMARY_CSV_COLUMNS, "member"]
    k = len(per["status"])
    # A store written before failed members' results were NaN (`KEPT_WHEN_FAILED`) gets
    # the same blank cells.
    failed = np.asarray(per["status"]) != "ok"

    def column(c):
        v = per[_CSV_SOURCE.get(c, c)]
        if failed.any() and _CSV_SOURCE.get(c, c) in SUMMARY_UNITS and c not in KEPT_WHEN_FAILED:
            v = np.where(failed, np.nan, np.asarray(v, dtype=float))
        return v

    cols = [values[key] for key in keys] + [column(c) for c in SUMMARY_CSV_COLUMNS]
    # Python scalars column by column (``tolist``), not element by element.
    cols = [np.asarray(col).tolist() for col in cols] + [range(start, start + k)]
    return header, list(zip(*cols, strict=True))


def member_values(ds, name: str) -> np.ndarray:
    """``name`` (a swept key or a per-member variable) for every member, in member order:
    a grid's swept coordinates broadcast over the members, nothing of the trajectories
    read."""
    dims = ds["status"].dims
    var = ds[name]
    if var.dims != dims:
        var = var.broadcast_like(ds["status"]).transpose(*dims)
    return np.asarray(var.values).reshape(-1)


def csv_cell(v):
    """A ``summary.csv`` cell: floats to 10 significant digits, non-finite ones empty."""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.10g}"
    return v


def summary_csv_sources() -> list[str]:
    """The per-member variables ``summary.csv`` reads."""
    return sorted({_CSV_SOURCE.get(c, c) for c in SUMMARY_CSV_COLUMNS})


def write_summary_rows(path, keys, values, per, block: int = 4096) -> None:
    """``summary.csv`` (`summary_rows`) from every member's swept ``values`` and
    per-member variables ``per`` (in member order), ``block`` members' rows at a time."""
    import csv

    size = len(per["status"])
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        for a in range(0, max(size, 1), block):
            b = min(a + block, size)
            header, rows = summary_rows(
                keys, {k: v[a:b] for k, v in values.items()}, {k: v[a:b] for k, v in per.items()},
                start=a,
            )  # fmt: skip
            if a == 0:
                w.writerow(header)
            w.writerows([csv_cell(v) for v in row] for row in rows)


def write_summary_csv(ds, path: pathlib.Path, block: int = 4096) -> None:
    """``summary.csv`` of a sweep's dataset (in memory or read from its store: only the
    per-member variables are read), ``block`` members' rows at a time."""
    keys = json.loads(ds.attrs["swept_keys"])
    values = {k: member_values(ds, k) for k in keys}
    per = {name: member_values(ds, name) for name in summary_csv_sources()}
    write_summary_rows(path, keys, values, per, block)


def write_netcdf(ds, path: pathlib.Path) -> str:
    """Write the dataset as netCDF; returns the engine used.

    Tries ``h5netcdf`` (needs ``h5py``), then ``netcdf4`` (both netCDF-4: strings and
    int64 kept), then ``scipy`` (netCDF-3: int64 stored as int32, strings as chars).
    """
    errors = []
    for engine in ("h5netcdf", "netcdf4"):
        try:
            ds.to_netcdf(path, engine=engine)
            return engine
        except (ImportError, ValueError, ModuleNotFoundError) as e:
            errors.append(f"{engine}: {e}")
            pathlib.Path(path).unlink(missing_ok=True)
    ds3 = ds.copy()
    for name, var in ds3.variables.items():
        if var.dtype == np.int64:
            ds3[name] = var.astype(np.int32)
    ds3.to_netcdf(path, engine="scipy")
    return "scipy"


def flat_members(ds):
    """The dataset with its swept dimensions stacked into one ``member`` dimension."""
    dims = list(ds["status"].dims)
    if dims == ["member"]:
        return ds
    return ds.stack(member=dims).reset_index("member", drop=False).transpose("member", ...)
