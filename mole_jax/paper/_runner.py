"""The generic runner: a `FigureSpec`'s sweeps under each reading, its plot under its own
reading, its checks under all; `write_figures` for the whole set."""

import pathlib
import time
from collections.abc import Sequence

import numpy as np

from .._errors import ConfigError
from .._progress import AbstractProgressMeter, QuietProgressMeter
from .._sweep import flat_members, sweep
from ._plots import save
from ._readings import READINGS, Reading, parse_readings
from ._registry import FIGURES
from ._report import render_json, render_markdown
from ._spec import Data, FigureResult, FigureSpec, FigureSweep, Finding


def _run_sweep(sw: FigureSweep, reading: Reading, parts: tuple[str, ...]):
    """One sweep under ``reading``: the flat dataset and the statuses of failed members."""
    ds = sweep(
        sw.base_for(reading, parts),
        sw.axes,
        mode=sw.mode,
        num_save=sw.num_save,
        chunk_size=sw.chunk,
        progress=None,
    )
    bad = [str(s) for s in np.asarray(ds["status"].values).ravel() if s != "ok"]
    return flat_members(ds), bad


def _judge(spec: FigureSpec, data: Data, failed: list[str]) -> list[tuple[str, str]]:
    """Each check's ``(result, verdict)``; ``"failed"`` for all if a member failed (its
    numbers would be NaN or cut short, so no verdict would mean anything)."""
    if failed:
        text = f"{len(failed)} member(s) failed: {failed[0]}"
        return [(text, "failed")] * len(spec.checks)
    return [check.judge(data) for check in spec.checks]


def _runs(spec: FigureSpec, readings: Sequence[Reading] | None) -> list[Reading]:
    """The distinct readings to run, the figure's own first: ``readings`` with the parts
    the figure does not depend on set to its own values."""
    wanted = [spec.reading, *(spec.run_reading(r) for r in readings or ())]
    return list(dict.fromkeys(wanted))


def _run_reading(spec, reading, out, meter, done) -> list[tuple[str, str]]:
    """Run ``spec``'s sweeps under ``reading`` and judge its checks; draw its PNGs into
    ``out`` if ``reading`` is the figure's own. ``done``: sweeps finished before."""
    data, failed = {}, []
    for k, (name, sw) in enumerate(spec.sweeps.items(), start=done + 1):
        data[name], bad = _run_sweep(sw, reading, spec.parts)
        failed += bad
        meter.step(k, info=f"{reading.name}: {name}")
    if failed:
        meter.message(f"Fig. {spec.number}, {reading.name}: {len(failed)} member(s) failed")
    if reading == spec.reading:
        for file, draw in spec.plots.items():
            save(draw(data), out / file)
    return _judge(spec, data, failed)


def _result(spec: FigureSpec, judged: dict, seconds: dict) -> FigureResult:
    """The `FigureResult`: verdicts under the figure's own reading, and per reading name
    for every reading in `READINGS` whose run is one of those in ``judged``."""
    covered = [r for r in READINGS if spec.run_reading(r) in judged]
    findings = []
    for k, check in enumerate(spec.checks):
        result, verdict = judged[spec.reading][k]
        readings = {r.name: judged[spec.run_reading(r)][k][1] for r in covered}
        results = {r.name: judged[r][k][0] for r in judged}
        findings.append(Finding(check.claim, result, verdict, readings, results))
    return FigureResult(
        spec.number,
        spec.title,
        list(spec.plots),
        spec.setup,
        findings,
        reading=spec.reading.name,
        fixed=dict(spec.fixed),
        reading_note=spec.reading_note,
        seconds=seconds,
    )


def run_figure(
    spec: FigureSpec,
    out: pathlib.Path,
    *,
    readings: Sequence[Reading] | None = None,
    progress: AbstractProgressMeter | None = None,
) -> FigureResult:
    """Run ``spec`` under its own reading (drawing its PNGs into ``out``) and under each
    of ``readings`` (checks only); every `Finding` gets the verdict per reading name."""
    meter = progress or QuietProgressMeter()
    runs = _runs(spec, readings)
    meter.init(f"Fig. {spec.number}", total=len(runs) * len(spec.sweeps), unit="sweeps")
    judged, seconds = {}, {}
    for i, reading in enumerate(runs):
        start = time.perf_counter()
        judged[reading] = _run_reading(spec, reading, out, meter, i * len(spec.sweeps))
        seconds[reading.name] = round(time.perf_counter() - start, 1)
    result = _result(spec, judged, seconds)
    meter.close(", ".join(f.verdict for f in result.findings))
    return result


def write_figures(
    out: str | pathlib.Path,
    *,
    only: Sequence[str] | None = None,
    progress: AbstractProgressMeter | None = None,
    readings: str | Sequence[str | Reading] = "all",
) -> list[FigureResult]:
    """Regenerate the figures (all, or those named in ``only``) into ``out``: one PNG per
    paper figure, ``figures.md`` and ``figures.json``.

    **Arguments:**

    - `out`: the folder to write (created if missing).
    - `only`: figure names (keys of `FIGURES`), default all.
    - `progress`: an `AbstractProgressMeter` (None: quiet).
    - `readings`: ``"all"`` (every reading in `READINGS`: the readings matrix),
      ``"default"`` (each figure under its own reading only) or reading names
      (``"total/independent/paper"``).

    **Returns:** the `FigureResult` list, in the order run.
    """
    names = list(only or FIGURES)
    for name in names:
        if name not in FIGURES:
            raise ConfigError(f"unknown figure {name!r}; choose from {', '.join(FIGURES)}")
    chosen = parse_readings(readings)
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    results = [run_figure(FIGURES[name], out, readings=chosen, progress=progress) for name in names]
    total = time.perf_counter() - start
    (out / "figures.md").write_text(render_markdown(results, total, readings=chosen))
    (out / "figures.json").write_text(render_json(results))
    return results
