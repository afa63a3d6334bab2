"""A figure as data: its sweeps, its plot and its checks (`FigureSpec`), and what running
it gives (`Finding`, `FigureResult`)."""

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from ._readings import DEFAULT_READING, Reading

#: A figure's finished datasets by sweep name, each with one ``member`` dimension
#: (`mole_jax.flat_members`) and the ``progress`` axis.
Data = Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class FigureSweep:
    """One `mole_jax.sweep` of a figure.

    **Arguments:**

    - `base`: the base run configuration (dict; docs/configuration.md).
    - `axes`: dotted key -> list of values.
    - `mode`: ``"grid"`` or ``"zip"``.
    - `num_save`: saved states per member (None: from the base's ``solver.save_interval``).
    - `chunk`: members per compiled batch; sweeps of one structure and chunk size share
      one compilation.
    - `per_memory`: extra base keys under one soil memory, e.g. a layer transition width
      that only ``"total"`` memory needs (nested dicts, merged one table deep).
    """

    base: dict
    axes: dict
    mode: str = "grid"
    num_save: int | None = None
    chunk: int = 1
    per_memory: Mapping[str, dict] = dataclasses.field(default_factory=dict)

    def base_for(self, reading: Reading, parts: tuple[str, ...]) -> dict:
        """The base under ``reading``: its ``parts`` set, then ``per_memory`` merged."""
        base = reading.apply(self.base, parts)
        for table, values in self.per_memory.get(reading.memory, {}).items():
            base[table] = {**base.get(table, {}), **values}
        return base


@dataclasses.dataclass(frozen=True)
class Check:
    """One claim of the paper and how to decide it: ``judge(data) -> (result, verdict)``,
    ``result`` being the deciding numbers as text, ``verdict`` one of ``"reproduced"``,
    ``"not reproduced"``, ``"partly"``."""

    claim: str
    judge: Callable[[Data], tuple[str, str]]


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    """A figure of the paper, declaratively.

    **Arguments:**

    - `number`, `title`, `setup`: as shown in ``figures.md``.
    - `sweeps`: name -> `FigureSweep`; the plot and the checks get the datasets by name.
    - `plots`: PNG file name -> ``draw(data)`` returning a matplotlib figure.
    - `checks`: the `Check`s, in the order of the paper's text.
    - `reading`: the figure's own reading (its PNGs and verdicts), default
      `DEFAULT_READING`.
    - `fixed`: reading parts the figure does not depend on -> why (``"n/a: open loop"``):
      under any reading those parts keep the figure's own values, so the run is shared.
    - `reading_note`: what the readings matrix should say about this figure (its own
      reading, a reading-specific setting), or "".
    """

    number: str
    title: str
    setup: str
    sweeps: Mapping[str, FigureSweep]
    plots: Mapping[str, Callable[[Data], Any]]
    checks: tuple[Check, ...]
    reading: Reading = DEFAULT_READING
    fixed: Mapping[str, str] = dataclasses.field(default_factory=dict)
    reading_note: str = ""

    @property
    def parts(self) -> tuple[str, ...]:
        """The reading parts that enter this figure's runs."""
        return tuple(p for p in ("memory", "actuation", "projection") if p not in self.fixed)

    def run_reading(self, reading: Reading) -> Reading:
        """The reading actually run for ``reading``: its fixed parts set to the figure's."""
        return reading.fixing({p: getattr(self.reading, p) for p in self.fixed})


@dataclasses.dataclass
class Finding:
    """One claim of the paper and what the model says about it.

    ``result`` and ``verdict`` are under the figure's own reading; ``readings`` maps
    reading names (``"incremental/independent/paper"``) to the verdict under each, and
    ``results`` the readings actually run (shared runs once) to their result texts."""

    claim: str
    result: str
    verdict: str  # "reproduced" | "not reproduced" | "partly" | "failed"
    readings: dict[str, str] = dataclasses.field(default_factory=dict)
    results: dict[str, str] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class FigureResult:
    """A figure run: its files, setup, findings, its own reading, the reading parts that
    do not enter it (``fixed``: part -> why), its `FigureSpec.reading_note` and the wall
    time per reading run, s."""

    number: str
    title: str
    files: list[str]
    setup: str
    findings: list[Finding]
    reading: str = DEFAULT_READING.name
    fixed: dict[str, str] = dataclasses.field(default_factory=dict)
    reading_note: str = ""
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)
