"""A sweep's results: the `xarray.Dataset`, ``summary.csv`` rows, netCDF."""

import json
import math
import pathlib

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
#: Summary variables named apart from the trajectory columns they total (``work``).
_SUMMARY_SOURCE = {"total_work": "work", "total_dissipation": "dissipation"}
#: Columns of ``summary.csv`` after the swept values (README.md, Parametric sweeps; then more).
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


def _coord(values: list) -> np.ndarray:
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return np.asarray(values, dtype=float)
    return np.asarray([v if isinstance(v, str) else json.dumps(v) for v in values], dtype=object)


def _key_attrs(name: str) -> dict:
    key = BY_NAME[name]
    return {"units": key.unit, "long_name": key.meaning}


def member_metrics(o: dict[str, np.ndarray]) -> dict[str, float]:
    """`mole_jax._run.metrics` of one member, NaN where undefined."""
    with np.errstate(all="ignore"):
        m = metrics(o)
    return {k: (np.nan if v is None else v) for k, v in m.items()}


def dataset(sw, cols, status, num_steps, memory, timing):
    """The results of a finished `Sweep` as an `xarray.Dataset`."""
    import xarray as xr

    from .. import __version__

    spec = sw.spec
    keys = list(spec.axes)
    n = sw.num_save
    if spec.mode == "grid":
        dims = keys
        shape = tuple(len(spec.axes[k]) for k in keys)
        coords = {k: (k, _coord(spec.axes[k]), _key_attrs(k)) for k in keys}
    else:
        dims = ["member"]
        shape = (sw.size,)
        coords = {"member": ("member", np.arange(sw.size))}
        coords.update({k: ("member", _coord(spec.axes[k]), _key_attrs(k)) for k in keys})
    coords["progress"] = (
        "progress",
        np.linspace(0.0, 1.0, n),
        {
            "units": "1",
            "long_name": "fraction of the run's duration, t / t_end (each member saves at "
            "t = progress * duration)",
        },
    )
    data = {}
    for c in COLUMNS:
        data[c] = ([*dims, "progress"], cols[c].reshape(*shape, n), {"units": UNITS[c]})
    per = [member_metrics({c: cols[c][i] for c in COLUMNS}) for i in range(sw.size)]
    for name, unit in SUMMARY_UNITS.items():
        if name == "duration":
            v = np.asarray(sw.members.duration, dtype=float)
        elif name == "path_length":
            v = np.asarray(sw.members.path_length, dtype=float)
        elif name == "num_steps":
            v = np.asarray(num_steps)
        else:
            v = np.array([m[_SUMMARY_SOURCE.get(name, name)] for m in per], dtype=float)
        data[name] = (dims, v.reshape(shape), {"units": unit, "long_name": f"per member: {name}"})
    data["status"] = (
        dims,
        np.asarray(status, dtype=object).reshape(shape),
        {"long_name": "solver status: 'ok' or why the member failed"},
    )
    warnings = ["; ".join(w) for w in sw.members.warnings]
    data["warnings"] = (
        dims,
        np.asarray(warnings, dtype=object).reshape(shape),
        {"long_name": "per member: configuration warnings ('' where none)"},
    )
    data["t"][2]["long_name"] = "time of each saved state, s (progress * duration)"
    attrs = {
        "title": "mole_jax parametric sweep",
        "mole_jax_version": __version__,
        "configuration": json.dumps(sw.resolved_base),
        "sweep": spec.to_json(),
        "sweep_mode": spec.mode,
        "swept_keys": json.dumps(keys),
        "num_members": sw.size,
        "num_save": n,
        "num_devices": len(sw.devices),
        "devices": json.dumps([str(d) for d in sw.devices]),
        "num_failed": int(sum(s != "ok" for s in status)),
        "num_warnings": int(sum(bool(w) for w in warnings)),
        "memory": json.dumps(memory),
        "bytes_per_member": memory["bytes_per_member"],
        "timing": json.dumps(timing),
        "alignment": "members share the progress axis (t / t_end); t, s_ref (planned arc "
        "length, m) and x_ref (planned depth, m) are variables on it",
        "units": "SI (m, kg, s, N, rad); DLS in deg/30 m",
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


def member_table(ds) -> tuple[list[str], list[list]]:
    """Rows of ``summary.csv``: swept values, then `SUMMARY_CSV_COLUMNS`, then the member
    index (last, so the first columns are the swept keys as README.md says)."""
    keys = json.loads(ds.attrs["swept_keys"])
    flat = ds.stack(_m=list(ds["status"].dims)) if ds["status"].ndim > 1 else ds
    dim = flat["status"].dims[0]
    rows = []
    for i in range(flat.sizes[dim]):
        row = []
        for k in keys:
            v = flat[k].values[i]
            row.append(v.item() if hasattr(v, "item") else v)
        for c in SUMMARY_CSV_COLUMNS:
            v = flat[_CSV_SOURCE.get(c, c)].values[i]
            v = v.item() if hasattr(v, "item") else v
            row.append(v)
        row.append(i)
        rows.append(row)
    return [*keys, *SUMMARY_CSV_COLUMNS, "member"], rows


def write_summary_csv(ds, path: pathlib.Path) -> None:
    import csv

    header, rows = member_table(ds)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in rows:
            w.writerow(
                [
                    ""
                    if isinstance(v, float) and not math.isfinite(v)
                    else (f"{v:.10g}" if isinstance(v, float) else v)
                    for v in row
                ]
            )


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
