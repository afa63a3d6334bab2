"""Extreme parameters: members at the extremes of ``soil.k1`` (1e-3 to 1e6 N/m), damping
(1e-3 to 1e4 kg/s), the PD gains (times 1e-3 to 1e3) and ``plan.speed`` (1e-4 to 0.1
m/s) each finish within the step budget, as success or with a status naming the failure;
failed members leave their chunk-mates bit-identical to a run without them; a step
budget that runs out says so, with the time reached.

One tracking structure on one device in chunks of two (two lanes of one loop: a member
and its mate run in lockstep), a short plan and a step budget of 400, so one compiled
program serves every sweep here. ``benchmarks/extremes.py`` runs the full grid of the
extremes against a benign sweep (docs/reliability.md, "Extreme parameters").
"""

import re

import jax
import numpy as np
import pytest

import mole_jax as mj
from mole_jax import _sweep
from mole_jax._config import BY_NAME
from mole_jax._sweep._dataset import SUMMARY_UNITS

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

MAX_STEPS = 400
BASE = {"plan": {"kickoff_depth": 0.2, "total_depth": 0.6}, "solver": {"max_steps": MAX_STEPS}}
KP, KD = BY_NAME["control.kp"].default, BY_NAME["control.kd"].default
K1, CX = BY_NAME["soil.k1"].default, BY_NAME["damping.cx"].default
TOL = (BY_NAME["solver.rtol"].default, BY_NAME["solver.atol"].default)
#: (soil.k1, damping.cx, gain factor, plan.speed, (rtol, atol)) per member.
MEMBERS = {
    "benign": (K1, CX, 1.0, 0.01, TOL),
    "budget": (K1, CX, 1.0, 0.01, (1e-12, 1e-15)),  # tolerances the budget cannot reach
    "benign 2": (2 * K1, CX / 2, 2.0, 0.005, TOL),
    "stiff": (1e6, 1e-3, 1e3, 0.1, TOL),
    "soft": (1e-3, 1e4, 1e-3, 1e-4, TOL),
    "stiff, slow": (1e6, 1e4, 1e-3, 1e-4, TOL),
    "soft, fast": (1e-3, 1e-3, 1e3, 0.1, TOL),
    "budget 2": (1e6, 1e-3, 1e3, 0.1, (1e-12, 1e-15)),
}
#: Statuses that name a failure (diffrax's outcomes, and a non-finite state).
NAMED = ("The maximum number of solver steps", "non-finite state")


def _sweep_of(names: list[str]):
    m = [MEMBERS[n] for n in names]
    axes = {
        "soil.k1": [x[0] for x in m],
        "damping.cx": [x[1] for x in m],
        "control.kp": [[g * x[2] for g in KP] for x in m],
        "control.kd": [[g * x[2] for g in KD] for x in m],
        "plan.speed": [x[3] for x in m],
        "solver.rtol": [x[4][0] for x in m],
        "solver.atol": [x[4][1] for x in m],
    }
    ds = mj.sweep(BASE, axes, mode="zip", num_save=5, chunk_size=2, devices=jax.devices()[:1],
                  progress=False)  # fmt: skip
    return _sweep.flat_members(ds)


@pytest.fixture(scope="module")
def extremes():
    names = list(MEMBERS)
    return names, _sweep_of(names)


def test_every_extreme_member_finishes_within_the_budget(extremes):
    names, flat = extremes
    status = [str(s) for s in flat["status"].values]
    steps = np.asarray(flat["num_steps"].values)
    assert (steps >= 1).all() and (steps <= MAX_STEPS).all(), dict(zip(names, steps, strict=True))
    for name, s in zip(names, status, strict=True):
        assert s == "ok" or s.startswith(NAMED), (name, s)
    # The budgets set to run out do; the benign members succeed.
    failed = {n for n, s in zip(names, status, strict=True) if s != "ok"}
    assert {"budget", "budget 2"} <= failed
    assert status[names.index("benign")] == status[names.index("benign 2")] == "ok"


def test_a_spent_budget_says_so_with_the_time_reached(extremes):
    names, flat = extremes
    i = names.index("budget")
    status = str(flat["status"].values[i])
    m = re.fullmatch(
        r"The maximum number of solver steps was reached\..* \(t = (\S+) s reached, (\S+) s "
        r"not, of (\S+) s\)",
        status,
    )
    assert m, status
    reached, next_saved, duration = map(float, m.groups())
    assert reached < next_saved <= duration
    assert duration == pytest.approx(float(flat["duration"].values[i]), rel=1e-3)
    assert int(flat["num_steps"].values[i]) == MAX_STEPS
    # What it reached is its last finite saved state; the next is not finite.
    t = np.asarray(flat["t"].values[i])
    x = np.asarray(flat["x"].values[i])
    k = int(np.flatnonzero(np.isfinite(x))[-1])
    assert t[k] == pytest.approx(reached, rel=1e-3) and not np.isfinite(x[k + 1])


def test_failed_members_leave_their_chunk_mates_bit_identical(extremes):
    """The sweep again without its failed members: every other member's trajectory, step
    count and metrics are the same bits, with a failing mate in its chunk or without."""
    names, flat = extremes
    ok = [n for n, s in zip(names, flat["status"].values, strict=True) if str(s) == "ok"]
    assert len(ok) < len(names)
    again = _sweep_of(ok)
    # In the first sweep "benign" shared its chunk with the failing "budget".
    assert names.index("benign") // 2 == names.index("budget") // 2
    variables = [v for v in again.data_vars if v not in ("status", "warnings")]
    assert {"x", "theta", "P", "num_steps", *SUMMARY_UNITS} <= set(variables)
    for j, name in enumerate(ok):
        i = names.index(name)
        for v in variables:
            a = np.asarray(flat[v].values[i])
            b = np.asarray(again[v].values[j])
            assert a.tobytes() == b.tobytes(), (name, v)
