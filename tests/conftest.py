"""Strict test settings, as diffrax's: float64 and strict dtype promotion."""

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import mole_jax  # noqa: E402,F401  (after the config: the package must work under it)


@pytest.fixture(scope="session")
def reference_dir():
    import pathlib

    here = pathlib.Path(__file__).resolve()
    for parent in here.parents:
        candidate = parent / "shared" / "reference"
        if candidate.is_dir():
            return candidate
        candidate = parent.parent / "shared" / "reference"
        if candidate.is_dir():
            return candidate
    pytest.skip("shared/reference not found beside the checkout")
