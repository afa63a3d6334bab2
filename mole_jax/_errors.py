"""The errors users see for bad input, and the one "did you mean" for unknown names."""

import difflib
from collections.abc import Iterable


class ConfigError(ValueError):
    """Bad input in a configuration: the message names the key and what is allowed."""


def closest(word: str, allowed: Iterable[str]) -> str | None:
    """The allowed name nearest to ``word`` (a likely typo), or None."""
    match = difflib.get_close_matches(word, list(allowed), n=1, cutoff=0.6)
    return match[0] if match else None


def unknown_key_message(key: str, allowed: Iterable[str], prefix: str = "") -> str:
    """``unknown key plan.radus (did you mean plan.radius?); allowed: ...``."""
    allowed = list(allowed)
    hint = closest(key, allowed)
    return (
        f"unknown key {prefix}{key}"
        + (f" (did you mean {prefix}{hint}?)" if hint else "")
        + f"; allowed: {', '.join(allowed)}"
    )


def check_known(table: dict, allowed: Iterable[str], prefix: str = "") -> None:
    """Raise `ConfigError` for the first key of ``table`` not in ``allowed``."""
    allowed = list(allowed)
    for key in table:
        if key not in allowed:
            raise ConfigError(unknown_key_message(key, allowed, prefix))
