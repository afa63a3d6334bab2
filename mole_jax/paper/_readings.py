"""Readings: the model's documented interpretations of the paper's ambiguities.

A reading fixes three structural choices (docs/model.md):

- ``soil.memory``: ``"incremental"`` (the reaction integrates ``dN/dt``, continuous across
  a layer interface) or ``"total"`` (Eq. 7 read literally, ``N = k_e s``); section 4.
- ``control.actuation``: ``"independent"`` (Eq. 24: ``P``, ``F`` and ``M_act`` act
  independently) or ``"lateral"`` (one lateral pad force ``F`` acting across the axis and
  as the torque ``F l_F``); section 5. Tracking runs only.
- ``soil.projection``: ``"paper"`` (Eqs. 14-15 as printed) or ``"tensor"`` (the rotated
  stiffness tensor's diagonal); section 3.

Each changes the compiled model, so a reading cannot be swept: it is applied by setting
those keys in every sweep's base, one sweep per reading.
"""

import dataclasses
import itertools
from collections.abc import Iterable, Sequence

from .._errors import ConfigError, closest

#: The values each part of a reading takes, the first being the default.
PARTS: dict[str, tuple[str, ...]] = {
    "memory": ("incremental", "total"),
    "actuation": ("independent", "lateral"),
    "projection": ("paper", "tensor"),
}
#: Where each part lives in a run configuration.
KEYS = {
    "memory": ("soil", "memory"),
    "actuation": ("control", "actuation"),
    "projection": ("soil", "projection"),
}


@dataclasses.dataclass(frozen=True)
class Reading:
    """One choice per ambiguity; `name` is ``"memory/actuation/projection"``."""

    memory: str = "incremental"
    actuation: str = "independent"
    projection: str = "paper"

    def __post_init__(self):
        for part, allowed in PARTS.items():
            if getattr(self, part) not in allowed:
                raise ConfigError(
                    f"reading: {part} must be one of {', '.join(allowed)}, "
                    f"got {getattr(self, part)!r}"
                )

    @property
    def name(self) -> str:
        return f"{self.memory}/{self.actuation}/{self.projection}"

    @property
    def short(self) -> str:
        """``inc/ind/paper``: the name with memory and actuation cut to three letters."""
        return f"{self.memory[:3]}/{self.actuation[:3]}/{self.projection}"

    @classmethod
    def from_name(cls, name: str) -> "Reading":
        parts = name.split("/")
        if len(parts) != 3:
            raise ConfigError(
                f"reading {name!r}: expected memory/actuation/projection, "
                f"e.g. {DEFAULT_READING.name!r}"
            )
        return cls(*parts)

    def apply(self, base: dict, parts: Iterable[str]) -> dict:
        """``base`` with the keys of ``parts`` (e.g. memory, projection) set to this
        reading's values; the other parts are left as the base has them."""
        out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
        for part in parts:
            table, key = KEYS[part]
            out[table] = {**out.get(table, {}), key: getattr(self, part)}
        return out

    def fixing(self, values: dict[str, str]) -> "Reading":
        """This reading with the parts in ``values`` replaced (the parts a figure does
        not depend on take the figure's own values: the run is the same)."""
        return dataclasses.replace(self, **values)


DEFAULT_READING = Reading()
#: Every reading: memory x actuation x projection, the default first.
READINGS: tuple[Reading, ...] = tuple(Reading(*v) for v in itertools.product(*PARTS.values()))


def parse_readings(readings: str | Sequence[str | Reading]) -> tuple[Reading, ...] | None:
    """``"all"`` -> `READINGS`; ``"default"`` -> None (each figure under its own reading
    only); a sequence of names or `Reading`s -> those."""
    if readings == "all":
        return READINGS
    if readings == "default":
        return None
    if isinstance(readings, str):
        hint = closest(readings, ("all", "default"))
        raise ConfigError(
            f"readings: unknown value {readings!r}"
            + (f" (did you mean {hint!r}?)" if hint else "")
            + "; choose all, default or a list of memory/actuation/projection names"
        )
    return tuple(r if isinstance(r, Reading) else Reading.from_name(r) for r in readings)
