"""``figures.md`` and ``figures.json``: the findings per figure, and the readings matrix
(claims as rows, readings as columns)."""

import dataclasses
import json
from collections.abc import Sequence

from ._readings import DEFAULT_READING, Reading
from ._spec import FigureResult

#: Matrix cells: short verdicts.
_CELL = {"reproduced": "yes", "not reproduced": "no", "partly": "partly", "failed": "failed"}
#: Marks for cells whose reading part does not enter the figure (same run as its own).
_MARK = {"actuation": "†", "projection": "‡"}


def _short(text: str, width: int) -> str:
    return text if len(text) < width else text[: width - 3] + "..."


def _cell(result: FigureResult, reading: Reading, verdict: str) -> str:
    cell = _CELL.get(verdict, verdict)
    marks = "".join(
        m
        for part, m in _MARK.items()
        if part in result.fixed and getattr(reading, part) != _own(result, part)
    )
    cell += marks
    return f"**{cell}**" if reading.name == result.reading else cell


def _own(result: FigureResult, part: str) -> str:
    return getattr(Reading.from_name(result.reading), part)


def reading_counts(results: Sequence[FigureResult], readings: Sequence[Reading]) -> dict:
    """Reading name -> ``(reproduced, partly)`` counts over every finding."""
    counts = {}
    for r in readings:
        verdicts = [f.readings.get(r.name) for res in results for f in res.findings]
        counts[r.name] = (verdicts.count("reproduced"), verdicts.count("partly"))
    return counts


def render_matrix(results: Sequence[FigureResult], readings: Sequence[Reading]) -> str:
    """The readings matrix in markdown: one row per claim, one column per reading, then
    the count of claims each reading reproduces (fully, and partly)."""
    head = "| claim | " + " | ".join(f"`{r.short}`" for r in readings) + " |"
    lines = [head, "|---|" + "---|" * len(readings)]
    for res in results:
        for k, f in enumerate(res.findings, start=1):
            cells = [_cell(res, r, f.readings.get(r.name, "")) for r in readings]
            claim = _short(f.claim, 70).replace("|", "/")
            lines.append(f"| {res.number}.{k} {claim} | " + " | ".join(cells) + " |")
    counts = reading_counts(results, readings)
    lines.append(
        "| **reproduced** | " + " | ".join(str(counts[r.name][0]) for r in readings) + " |"
    )
    lines.append("| partly | " + " | ".join(str(counts[r.name][1]) for r in readings) + " |")
    return "\n".join(lines) + "\n"


def headline(results: Sequence[FigureResult], readings: Sequence[Reading]) -> str:
    """Which reading(s) reproduce the most claims."""
    counts = reading_counts(results, readings)
    n = sum(len(r.findings) for r in results)
    best = max(c[0] for c in counts.values())
    top = [name for name, c in counts.items() if c[0] == best]
    return f"Most claims reproduced: {best} of {n}, under " + ", ".join(f"`{t}`" for t in top) + "."


def _notes(results) -> list[str]:
    notes = [f"- Fig. {r.number}: {r.reading_note}" for r in results if r.reading_note]
    turning = [r.number for r in results if "projection" not in r.fixed]
    if turning:
        notes.append(
            "- The projection enters every figure whose body turns, so these run under both: "
            f"Figs. {', '.join(turning)}."
        )
    return [*notes, ""] if notes else []


def _readings_section(results, readings, total_s) -> list[str]:
    per_reading = {}
    for res in results:
        for name, s in res.seconds.items():
            per_reading[name] = per_reading.get(name, 0.0) + s
    return [
        "## Readings",
        "",
        "Each claim checked under every reading of the paper's ambiguities (docs/model.md): "
        "soil memory (`incremental` | `total`, section 4), actuation (`independent` | "
        "`lateral`, section 5; tracking runs only) and projection (`paper` | `tensor`, "
        "section 3). Columns are `memory/actuation/projection`, cut to three letters "
        "(`inc/ind/paper` is `incremental/independent/paper`); figures.json names them in "
        "full. Bold: the figure's own reading (its section below and its PNGs). "
        "† n/a: open loop (no controller, so no actuation: the same run as the `ind` "
        "column). ‡ n/a: theta = 0 (thrust alone keeps the axis vertical, where both "
        "projections agree: the same run as the `paper` column).",
        "",
        render_matrix(results, readings).rstrip("\n"),
        "",
        headline(results, readings),
        "",
        *_notes(results),
        f"Wall time per reading run (s; shared runs counted once, under the figure's own "
        f"values), of {total_s:.0f} s in all:",
        "",
        "| reading | wall time [s] |",
        "|---|---|",
        *(f"| `{name}` | {s:.0f} |" for name, s in per_reading.items()),
        "",
    ]


def _under_readings(f) -> str:
    by = {}
    for name, v in f.readings.items():
        by.setdefault(v, []).append(Reading.from_name(name).short)
    if len(by) == 1:
        (v,) = by
        return f"{v} under all {len(f.readings)} readings"
    return "; ".join(f"{v} under {', '.join(names)}" for v, names in by.items())


def _figure_section(r: FigureResult, with_readings: bool) -> list[str]:
    fixed = "".join(f"; {part} {why}" for part, why in r.fixed.items())
    lines = [
        f"## Fig. {r.number}: {r.title}",
        "",
        f"Files: {', '.join(r.files)}",
        "",
        f"Setup: {r.setup}",
        "",
        f"Reading: `{r.reading}`{fixed}.",
        "",
    ]
    for fd in r.findings:
        lines += [f"- **Paper:** {fd.claim}", f"  **Model:** {fd.result}"]
        lines.append(f"  **Verdict: {fd.verdict}.**")
        if with_readings:
            lines.append(f"  Readings: {_under_readings(fd)}.")
        default = DEFAULT_READING.name
        if r.reading != default and default in fd.results:
            lines.append(f"  Under `{default}`: {fd.results[default]} ({fd.readings[default]}).")
        lines.append("")
    return lines


def render_markdown(
    results: Sequence[FigureResult], total_s: float, *, readings: Sequence[Reading] | None
) -> str:
    """``figures.md``: the summary table, the readings matrix (when ``readings`` were
    run) and one section per figure."""
    from .._version import __version__

    lines = [
        "# The paper's figures, regenerated by mole_jax",
        "",
        f"mole_jax {__version__}; `mole-jax figures` ran in {total_s:.0f} s"
        + (f" under {len(readings)} readings" if readings else "")
        + ". Each figure's members ran as one batched sweep (`mole_jax.sweep`). Verdicts "
        "compare the model (docs/model.md: incremental soil memory, `paper` projection, "
        "independent actuation unless stated) with the claims of the paper's Sections 3-4; "
        "a claim the model does not reproduce is a finding about the model or the paper, "
        "stated plainly.",
        "",
        "| figure | claim | verdict |",
        "|---|---|---|",
    ]
    for r in results:
        for fd in r.findings:
            lines.append(f"| {r.number} | {_short(fd.claim, 90)} | {fd.verdict} |")
    lines.append("")
    if readings:
        lines += _readings_section(results, readings, total_s)
    for r in results:
        lines += _figure_section(r, bool(readings))
    return "\n".join(lines) + "\n"


def render_json(results: Sequence[FigureResult]) -> str:
    """``figures.json``: the results as a list of objects (`FigureResult` fields)."""
    return json.dumps([dataclasses.asdict(r) for r in results], indent=1) + "\n"
