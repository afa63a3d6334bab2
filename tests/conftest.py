"""Strict test settings, as diffrax's: float64 and strict dtype promotion; and the process
set up as the ``mole-jax`` command sets up its own (`mole_jax.setup`: the persistent
compilation cache in the user's cache folder, so that a second run of the suite compiles
little, ``EQX_ON_ERROR=nan``, one CPU device per core), which importing mole_jax does not
do."""

import pathlib

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

import mole_jax  # noqa: E402  (after the config: the package must work under it)

mole_jax.setup()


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


#: The modules that take longest with an empty compilation cache, longest first (each
#: module's wall time in a cold run, measured per test by its start times; order only
#: matters roughly). They are collected first: ``--dist loadscope`` hands the workers
#: whole modules in collection order, so a long module collected last would leave the
#: other worker idle while it runs (longest-first scheduling).
LONGEST_FIRST = (
    "test_gradient_matrix.py", "test_analytic.py", "test_rosenbrock.py", "test_distributed.py",
    "test_benchmarks_smoke.py", "test_design.py", "test_posterior.py", "test_gradients.py",
    "test_sensitivity.py",
    "test_sweep.py", "test_calibrate.py", "test_testset.py", "test_cache.py", "test_adjoint.py",
    "test_program.py", "test_lm.py",
)  # fmt: skip


def pytest_collection_modifyitems(config, items):
    """The quick tier (``-m "not slow"``) leaves out what compiles or runs long: a module
    marks its tests ``slow`` (``pytestmark``, or one by one), or names the fixtures that do
    in ``SLOW_FIXTURES``, and every test using one of them is marked here. The modules of
    `LONGEST_FIRST` are moved to the front, in that order (each module's own order kept)."""
    for item in items:
        slow = getattr(item.module, "SLOW_FIXTURES", ())
        if set(slow) & set(item.fixturenames):
            item.add_marker(pytest.mark.slow)
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
