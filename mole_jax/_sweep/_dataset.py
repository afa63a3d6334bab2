"""A sweep's results: the `xarray.Dataset`, ``summary.csv`` rows, netCDF."""

import json
import math
import pathlib

import diffrax
import numpy as np

from .._config import BY_NAME
from .._outputs import EXTRA_COLUMNS, TRAJECTORY_COLUMNS, UNITS
from .._run import batch_metrics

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


def with_time_reached(status: np.ndarray, result: np.ndarray, columns, duration) -> np.ndarray:
    """``status`` with, for each failed member that was integrated, how far it got: the
    time of its last finite saved state (``columns``' ``t``, ``x``, ``y``, ``theta``,
    ``(members, num_save)``), of its ``duration`` (s). The solver stopped (or its state
    blew up) between that saved time and the next."""
    from .._simulate import is_input_error

    failed = [i for i, s in enumerate(status) if s != "ok" and not is_input_error(int(result[i]))]
    if not failed:
        return status
    out = status.copy()
    t = np.asarray(columns["t"], dtype=float)
    ok = np.ones(t.shape, bool)
    for name in ("x", "y", "theta"):
        ok &= np.isfinite(np.asarray(columns[name], dtype=float))
    budget = diffrax.RESULTS[diffrax.RESULTS.max_steps_reached]  # the step budget spent
    for i in failed:
        last = int(np.flatnonzero(ok[i])[-1]) if ok[i].any() else None
        if last is None:
            where = "no finite saved state"
        elif status[i] == budget and last + 1 < t.shape[1]:
            where = (
                f"t = {t[i, last]:.4g} s reached, {t[i, last + 1]:.4g} s not, of "
                f"{float(duration[i]):.4g} s"
            )
        else:
            where = (
                f"last finite saved state at t = {t[i, last]:.4g} s of {float(duration[i]):.4g} s"
            )
        out[i] = f"{status[i]} ({where})"
    return out


def chunk_summaries(sw, index: np.ndarray, r) -> dict[str, np.ndarray]:
    """The per-member variables (`SUMMARY_UNITS`, ``status``, ``warnings``) of members
    ``index`` from their `ChunkResult` ``r``: each ``(len(index),)``."""
    cols = r.columns
    blocks = cols.num_blocks() if hasattr(cols, "num_blocks") else 1
    if blocks > 1:  # row by row reductions: block by block, without joining the columns
        parts = [batch_metrics(cols.block(b)) for b in range(blocks)]
        m = {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}
    else:
        m = batch_metrics(cols)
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
    out["status"] = with_time_reached(
        status_messages(r.result, r.finite), r.result, cols, out["duration"]
    )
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
    from .._version import __version__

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
    cols = [values[key] for key in keys] + [per[_CSV_SOURCE.get(c, c)] for c in SUMMARY_CSV_COLUMNS]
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
                keys,
                {k: v[a:b] for k, v in values.items()},
                {k: v[a:b] for k, v in per.items()},
                start=a,
            )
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
