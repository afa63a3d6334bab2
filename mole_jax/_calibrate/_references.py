"""Reference trajectories: reading them (`read_reference_csv`), describing them
(`Reference`) and preparing them for the loss (`prepare_reference`).

A reference ``r`` holds channels ``c`` (any of ``x, y, theta, P, F, M``; m, m, rad, N, N,
N m) at its own times ``t_i`` (s), which become the solve's save times (the run's duration
is the last one). Each channel has a scale ``s_rc`` (default: the standard deviation of its
values in the reference), by which its residuals are divided. Open-loop references give
``P, F, M`` as inputs, not predictions: those channels are not fitted there (with a
warning).

**Missing values.** Empty cells and NaN in a channel are missing values: by default
(``missing = "ignore"``) they are left out of the fit (with a warning that counts them);
``missing = "error"`` refuses them. Times must all be given.

**Samples on a jump.** Where a tracking run's plan changes segment (and where it ends),
the planned rate jumps, so the actuator outputs ``P, F, M`` jump too: at a sample within
`JUMP_TOLERANCE` (relative: a few ulps, or a time printed to 9 significant digits) of
such a time the model is two-valued (the force just
before and just after). A log recorded one side, and compared with the other it gives one
residual large enough to decide the fit; nor can the data say which side they recorded
(comparing with the nearer side makes the loss two-branched in the gains that set the
jump, and a fit from afar takes the wrong branch). So ``P, F, M`` at those samples are
left out (the positions, continuous, stay), and each such sample is listed in
``PreparedReference.jump_samples`` (``fit.json``: ``jump_samples``). What that costs:
a derivative gain acts mainly on the rate error, which is large only just after a jump,
so a log sampled too coarsely to see the transient cannot determine it, and the report
says so.
"""

import csv
import dataclasses
import math
import pathlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from .._config import RunConfig, load_run, read_toml
from .._errors import ConfigError
from ._checks import check_choice, check_positive, is_number

#: Channels a reference may hold, in order, and their units.
CHANNELS = ("x", "y", "theta", "P", "F", "M")
#: How many channels a reference has (`CHANNELS`): the last axis of its arrays.
NUM_CHANNELS = len(CHANNELS)
CHANNEL_UNITS = {"x": "m", "y": "m", "theta": "rad", "P": "N", "F": "N", "M": "N m"}
_INPUTS = ("P", "F", "M")  # inputs, not predictions, of an open-loop run
#: How to treat missing values (empty cells, NaN) in a channel.
MISSING = ("ignore", "error")
#: A sample within this relative distance of a plan jump is "on" it (``|t - J| <=
#: JUMP_TOLERANCE max(|J|, 1 s)``): a few ulps, or the rounding of a log's timestamps
#: printed to 9 significant digits, far below any sampling interval.
JUMP_TOLERANCE = 1e-9
_ON_JUMP = "left out: on a plan jump, where the planned rate and so P, F, M jump (two-valued)"


def read_reference_csv(path: str | pathlib.Path) -> dict[str, np.ndarray]:
    """Read a reference trajectory: a CSV with a header row, column ``t`` (s) and any of
    ``x, y, theta, P, F, M`` (SI). Other columns are ignored (a ``trajectory.csv``
    written by ``mole-jax simulate`` works as it is). Raises `ConfigError` naming the
    file, and the file's line and the column, on unreadable files, missing ``t``, no
    usable column, a used column named twice or non-numeric values."""
    return _read_csv(path)[0]


def _read_csv(path: str | pathlib.Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """`read_reference_csv`'s columns, and each data row's line in the file (1-based,
    as an editor counts them: blank lines and the header included)."""
    path = pathlib.Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            # A quoted cell may span lines: a row's line is the one it starts on.
            rows, lines, start = [], [], 1
            for row in reader:
                if row and any(c.strip() for c in row):
                    rows.append(row)
                    lines.append(start)
                start = reader.line_num + 1
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(
            f"{path}: cannot read data file ({getattr(e, 'strerror', None) or e})"
        ) from None
    except csv.Error as e:
        raise ConfigError(f"{path}: not a CSV file ({e})") from None
    if not rows:
        raise ConfigError(f"{path}: empty data file")
    header = [h.strip() for h in rows[0]]
    if "t" not in header:
        raise ConfigError(f"{path}: line {lines[0]}: no column 't' (header: {', '.join(header)})")
    used = [c for c in ("t", *CHANNELS) if c in header]
    for c in used:
        if header.count(c) > 1:
            raise ConfigError(
                f"{path}: line {lines[0]}: column {c} is named {header.count(c)} times in "
                "the header; name each column once"
            )
    if len(used) == 1:
        raise ConfigError(
            f"{path}: line {lines[0]}: no usable column: need any of {', '.join(CHANNELS)} "
            "besides t"
        )
    if len(rows) == 1:
        raise ConfigError(f"{path}: no data rows (only the header, line {lines[0]})")
    columns = {name: header.index(name) for name in used}
    first = [rows[1][j].strip() if j < len(rows[1]) else "" for j in columns.values()]
    if all(c and not _is_float(c) for c in first):
        raise ConfigError(
            f"{path}: line {lines[1]}: no numbers ({', '.join(first)}): a units row? Below "
            "the header every row holds numbers, in SI units"
        )
    out = {name: _column(path, rows, lines, j, name) for name, j in columns.items()}
    return out, np.asarray(lines[1:])


def _column(
    path: pathlib.Path, rows: list[list[str]], lines: list[int], j: int, name: str
) -> np.ndarray:
    """Column ``j`` of the data rows as floats (empty cells are NaN)."""
    values = []
    for k, row in enumerate(rows[1:], start=1):
        cell = row[j].strip() if j < len(row) else ""
        try:
            values.append(float(cell) if cell else math.nan)
        except ValueError:
            raise ConfigError(
                f"{path}: line {lines[k]}, column {name}: not a number: {cell!r}"
            ) from None
    return np.asarray(values, dtype=float)


def _is_float(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


@dataclasses.dataclass
class Reference:
    """One reference trajectory and the run configuration that should reproduce it.

    **Arguments:**

    - `config`: the run configuration (TOML path, dict in the schema of
      ``docs/configuration.md``, or None for Table 2); its values are the starting
      guesses.
    - `data`: a CSV path (`read_reference_csv`) or a dict with ``"t"`` (s) and any of
      ``x, y, theta, P, F, M`` (SI), 1-D arrays of equal length.
    - `weight`: ``w_r`` (default 1).
    - `name`: for messages and plots (default: the data file's stem or ``ref<i>``).
    - `channels`: restrict the channels used (default: all present).
    - `scales`: per-channel scale ``s_rc`` in channel units (default: the channel's
      standard deviation in the reference).
    - `missing`: ``"ignore"`` (default: empty cells and NaN are left out, with a
      warning) or ``"error"``.
    - `offset`: fit the log's time offset ``delta`` (s): the model at ``t + delta`` (the
      save times move; at rest before the run starts) is compared with the data at
      ``t``. True: within one median sample spacing either way; or ``[lower, upper]``
      (s, lower < 0 < upper). Parameter ``"<name>.offset"``. (Samples on a plan jump are
      found at the log's own times.)
    - `bias`: channels whose constant bias ``b_c`` (channel units; data = true + b) is
      fitted: ``"<name>.bias.<c>"``, unbounded, starting at 0.
    """

    config: Any
    data: Any
    weight: float = 1.0
    name: str | None = None
    channels: Sequence[str] | None = None
    scales: dict[str, float] | None = None
    missing: str = "ignore"
    offset: bool | Sequence[float] = False
    bias: Sequence[str] = ()


@dataclasses.dataclass
class PreparedReference:
    """A validated reference: its run, and its data as ``(n, 6)`` arrays over `CHANNELS`
    (``obs`` is 0 and ``mask`` 0 where a channel is unused; ``scale`` is 1 there)."""

    name: str
    run: RunConfig
    raw: dict  # the run configuration as given (for the ties of its defaults)
    ts: np.ndarray  # (n,) s
    obs: np.ndarray  # (n, 6)
    mask: np.ndarray  # (n, 6), 0/1
    scale: np.ndarray  # (6,)
    weight: float
    channels: tuple[str, ...]
    #: Samples on a plan jump whose ``P, F, M`` are left out: ``{"t", "channels",
    #: "treatment"}`` each.
    jump_samples: list = dataclasses.field(default_factory=list)
    #: The fitted time offset's bounds (s), or None; the channels with a fitted bias.
    offset: tuple[float, float] | None = None
    bias: tuple[str, ...] = ()


def prepare_reference(ref: Reference, i: int, warnings: list[str]) -> PreparedReference:
    """Validate reference ``i`` (`ConfigError` naming it) and stack its channels."""
    raw, run = _run(ref.config, i)
    data, where, default_name, lines = _data(ref.data, i)
    name = ref.name or default_name
    t = _times(data, where)
    present = _channels(ref.channels, data, run.tracking, where, name, warnings)
    check_choice(f"reference {name}: missing", ref.missing, MISSING)
    _check_columns(data, present, t, where, ref.missing == "error", lines)
    check_positive(f"reference {name}: weight", ref.weight, finite=True)
    scales = _user_scales(ref.scales, name)
    obs, mask, scale = _stack(data, present, scales, t.size, where)
    _warn_missing(mask, data, present, name, warnings)
    listed = _on_jumps(run, t, mask, name, warnings)
    offset = _offset(ref.offset, t, name)
    bias = _bias(ref.bias, present, name)
    return PreparedReference(
        name, run, raw, t, obs, mask, scale, float(ref.weight), tuple(present), listed, offset, bias
    )


def _offset(offset, t: np.ndarray, name: str) -> tuple[float, float] | None:
    if offset is False or offset is None:
        return None
    if offset is True:
        d = float(np.median(np.diff(t)))
        return (-d, d)
    ok = (
        isinstance(offset, list | tuple)
        and len(offset) == 2
        and all(is_number(v) and math.isfinite(v) for v in offset)
    )
    if not ok or not (offset[0] < 0 < offset[1]):
        raise ConfigError(
            f"reference {name}: offset must be true, false or [lower, upper] in s with "
            f"lower < 0 < upper; got {offset!r}"
        )
    return (float(offset[0]), float(offset[1]))


def _bias(bias, present: list[str], name: str) -> tuple[str, ...]:
    if isinstance(bias, str) or not all(isinstance(c, str) for c in bias):
        raise ConfigError(f"reference {name}: bias must be a list of channel names")
    for c in bias:
        if c not in present:
            raise ConfigError(
                f"reference {name}: bias: {c!r} is not a fitted channel of this reference "
                f"(fitted: {', '.join(present)})"
            )
    return tuple(c for c in CHANNELS if c in bias)


def _warn_missing(mask, data, present, name, warnings) -> None:
    counts = {c: int(np.sum(~np.isfinite(np.asarray(data[c], dtype=float)))) for c in present}
    counts = {c: k for c, k in counts.items() if k}
    if counts:
        what = ", ".join(f"{c}: {k}" for c, k in counts.items())
        warnings.append(
            f"reference {name}: missing values (empty cells or NaN) left out of the fit ({what})"
        )


def _on_jumps(
    run: RunConfig, t: np.ndarray, mask: np.ndarray, name: str, warnings: list[str]
) -> list[dict]:
    """Leave out ``P, F, M`` at samples on a plan jump (see the module docstring); their
    listing."""
    jumps = run.model.driver.jump_times()
    if jumps is None:
        return []
    jumps = np.asarray(jumps, dtype=float)
    tolerance = JUMP_TOLERANCE * np.maximum(np.abs(jumps), 1.0)
    near = np.abs(t[:, None] - jumps[None, :]) <= tolerance[None, :]
    listed = []
    cols = [CHANNELS.index(c) for c in _INPUTS]
    for i in np.flatnonzero(near.any(axis=1)):
        used = [c for c, j in zip(_INPUTS, cols, strict=True) if mask[i, j] > 0]
        if not used:
            continue
        mask[i, cols] = 0.0
        listed.append({"t": float(t[i]), "channels": used, "treatment": _ON_JUMP})
    if listed:
        times = ", ".join(f"{e['t']:g}" for e in listed)
        warnings.append(
            f"reference {name}: P, F, M at t = {times} s left out: on a plan segment change, "
            "where the actuator outputs jump (the model has two values there)"
        )
    return listed


def _run(source: Any, i: int) -> tuple[dict, RunConfig]:
    if isinstance(source, str | pathlib.Path):
        raw, label = read_toml(source), str(source)
    elif isinstance(source, dict):
        raw, label = source, "config"
    elif source is None:
        raw, label = {}, "default"
    else:
        raise ConfigError(f"reference {i}: config must be a path, a dict or None, got {source!r}")
    return raw, load_run(raw, name=label)


def _data(source: Any, i: int) -> tuple[dict[str, np.ndarray], str, str, np.ndarray | None]:
    """The data's columns, how messages name them, the reference's default name, and
    each row's line in the file (None for data given as arrays)."""
    if isinstance(source, str | pathlib.Path):
        data, lines = _read_csv(source)
        return data, str(source), pathlib.Path(source).stem, lines
    if isinstance(source, dict):
        data = {k: np.asarray(v, dtype=float) for k, v in source.items()}
        return data, f"reference {i} data", f"ref{i}", None
    raise ConfigError(f"reference {i}: data must be a CSV path or a dict of arrays")


def _times(data: dict, where: str) -> np.ndarray:
    if "t" not in data:
        raise ConfigError(f"{where}: no column 't'")
    t = np.asarray(data["t"], dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ConfigError(f"{where}: column t must hold at least 2 times")
    return t


def _channels(
    requested, data: dict, tracking: bool, where: str, name: str, warnings: list[str]
) -> list[str]:
    """The fitted channels: those requested (default: all present), less an open-loop
    run's inputs."""
    present = [c for c in CHANNELS if c in data]
    if requested is not None:
        for c in requested:
            if c not in CHANNELS:
                raise ConfigError(
                    f"{where}: channels: unknown channel {c!r}; allowed: {', '.join(CHANNELS)}"
                )
            if c not in data:
                raise ConfigError(f"{where}: channels: {c!r} is not in the data")
        present = [c for c in CHANNELS if c in requested]
    inputs = [] if tracking else [c for c in present if c in _INPUTS]
    if inputs:
        warnings.append(
            f"reference {name}: open-loop run: {', '.join(inputs)} are inputs, not "
            "predictions; those channels are not fitted"
        )
        present = [c for c in present if c not in inputs]
    if not present:
        raise ConfigError(f"{where}: no usable column: need any of {', '.join(CHANNELS)}")
    return present


def _row(lines: np.ndarray | None, k: int) -> str:
    """Where data row ``k`` (0-based) is: its line in the file, or its row (1-based) of
    arrays."""
    return f"line {int(lines[k])}" if lines is not None else f"row {k + 1}"


def _check_columns(
    data: dict,
    present: list[str],
    t: np.ndarray,
    where: str,
    strict: bool,
    lines: np.ndarray | None = None,
) -> None:
    """Every used column matches ``t``; ``t`` is finite and increasing from >= 0; the
    channels are finite where ``strict`` (else NaN is a missing value), never infinite,
    and each has at least one value. ``lines``: each row's line in the file, which the
    messages give (else the row)."""
    for c in ("t", *present):
        v = np.asarray(data[c], dtype=float)
        if v.shape != t.shape:
            raise ConfigError(f"{where}: column {c} has {v.size} values, t has {t.size}")
        bad = np.isinf(v) if (c != "t" and not strict) else ~np.isfinite(v)
        if bad.any():
            k = int(np.argmax(bad))
            what = "infinite values" if c != "t" and not strict else "NaN or missing values"
            hint = ""
            if c == "t":
                hint = " (times must all be given)"
            elif strict:
                hint = " (missing = 'error'; 'ignore' leaves them out)"
            raise ConfigError(f"{where}: column {c} has {what} (first at {_row(lines, k)}){hint}")
        if c != "t" and not np.isfinite(v).any():
            raise ConfigError(f"{where}: column {c} has no values")
    if not np.all(np.diff(t) > 0):
        k = int(np.argmax(~(np.diff(t) > 0)))
        again = " again" if t[k + 1] == t[k] else ""
        raise ConfigError(
            f"{where}: column t must be strictly increasing "
            f"({_row(lines, k + 1)}: {t[k + 1]:g}{again} after {t[k]:g})"
        )
    if t[0] < 0:
        raise ConfigError(
            f"{where}: column t must be >= 0 (the run starts at t = 0; {_row(lines, 0)}: {t[0]:g})"
        )


def _user_scales(scales: dict | None, name: str) -> dict[str, float]:
    scales = dict(scales or {})
    for c, s in scales.items():
        if c not in CHANNELS:
            raise ConfigError(f"reference {name}: scale: unknown channel {c!r}")
        check_positive(f"reference {name}: scale.{c}", s, finite=True)
    return scales


def _stack(data: dict, present: list[str], scales: dict, n: int, where: str):
    """``(obs, mask, scale)``: the used channels in the columns of `CHANNELS`."""
    obs, mask = np.zeros((n, NUM_CHANNELS)), np.zeros((n, NUM_CHANNELS))
    scale = np.ones(NUM_CHANNELS)
    for j, c in enumerate(CHANNELS):
        if c not in present:
            continue
        v = np.asarray(data[c], dtype=float)
        given = np.isfinite(v)
        s = float(scales.get(c, np.std(v[given])))
        if not s > 0:
            raise ConfigError(
                f"{where}: column {c} is constant: no default scale; give the reference a "
                f"scale for {c} or leave the channel out"
            )
        # Missing values: 0 in the data (never NaN, which a 0 weight would not cancel).
        obs[:, j], mask[:, j], scale[j] = np.where(given, v, 0.0), given.astype(float), s
    return obs, mask, scale
