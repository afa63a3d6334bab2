"""Strict test settings, as diffrax's: float64 and strict dtype promotion."""

import pathlib

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import mole_jax  # noqa: E402,F401  (after the config: the package must work under it)


def _shared_reference():
    """``shared/reference`` beside the checkout (where the project's CI lays it), if any."""
    here = pathlib.Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "shared" / "reference"
        if candidate.is_dir():
            return candidate
    return None


@pytest.fixture(scope="session")
def reference_dir():
    """The independent reference trajectories: a copy ships in tests/reference/ so the suite
    runs anywhere; test_reference.py checks it is identical to shared/reference/ when that
    is present."""
    return pathlib.Path(__file__).resolve().parent / "reference"


@pytest.fixture(scope="session")
def shared_reference_dir():
    found = _shared_reference()
    if found is None:
        pytest.skip("shared/reference is not beside this checkout; using the shipped copy")
    return found
