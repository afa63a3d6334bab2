"""The order a sweep's members run in: their own (default), or by expected solver cost.

The members of a chunk step in lockstep (each device's loop runs until its slowest member
is done), so a chunk costs its slowest member's steps times its size. Sorting members by
an estimate of their steps puts members of similar cost together; results are still
written to each member's own index.

**The estimate** (`expected_cost`) need only rank members of one sweep, and all members of
a sweep share one structure (driver, soil model, solver). The step count of the default
Rosenbrock (L-stable, order ``p = 4``) is set by accuracy, not stiffness: steps scale like
``(a / rtol)^(1/(p+1))`` where ``a`` is the size of what must be resolved. Measured on a
Table 2 grid (``plan.speed`` 0.001-0.02 m/s x ``plan.radius`` 30-300 m x ``soil.k1``,
default tolerances): steps run from 147 to 247 and *fall* as the run lasts longer, so
``duration x the stiffest rate`` ranks them backwards (Spearman -0.70). What grows the
steps is how hard the plan turns against the controller's fixed time scale: the plan's
turn rate ``V_s max|kappa|`` (1/s, Spearman +0.70), and the tolerance (rtol 1e-3, 1e-4,
1e-6: 40, 108, 212 steps at 2 mm/s). Open-loop runs barely depend on their duration
(78, 127, 128, 129 steps for 1, 10, 100, 1000 s): the transient is resolved, then the
steps grow long. Hence, per member:

- tracking: ``(V_s max|kappa| + 1 / T) / rtol`` (the ``1/T`` term ranks straight plans);
- open loop: ``log(1 + T / 1 s) / rtol``.

**Why it is not the default** (``order="given"`` is). Measured on the 10,000-member grid of
``benchmarks/sweep_e2e.py`` (``plan.radius`` 30-300 m x ``plan.speed`` 2-10 mm/s, default
tolerances): the members take 177-238 steps, and the grid's own order packs them best.
Lockstep efficiency (member steps over what the per-device loops ran), computed from the
members' steps: 0.946 in the grid's own order, whose neighbours share a radius (the
sweep's own ``lockstep_efficiency`` reads the same); 0.903 sorted by the estimate above
(Spearman 0.63 against the steps), 0.887 in a random order, 0.972 sorted by the true
steps. A grid's neighbours are alike, so its own order
is the better default; ``"cost"`` stays for member lists with no such order.
"""

import numpy as np

from .._control import PDTracking

#: How members are ordered into chunks: ``"cost"`` (by `expected_cost`) or ``"given"``.
ORDERS = ("cost", "given")


def expected_cost(members) -> np.ndarray:
    """A cheap, rank-only estimate of each member's solver steps (see the module docstring)."""
    duration = np.asarray(members.duration, dtype=float)
    rtol = np.asarray(members.rtol, dtype=float)
    driver = members.model.driver
    if isinstance(driver, PDTracking):
        plan = driver.plan
        kappa = np.abs(np.asarray(plan.curvatures, dtype=float)).reshape(members.size, -1)
        speed = np.broadcast_to(np.asarray(plan.speed, dtype=float), (members.size,))
        activity = speed * kappa.max(axis=1, initial=0.0) + 1.0 / duration
    else:
        activity = np.log1p(duration / 1.0)
    return activity / rtol


def run_order(members, order: str = "cost") -> np.ndarray:
    """Member indices in the order they run: by `expected_cost` (stable: ties keep the
    members' own order, so the order is the same in every process), or as given."""
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    if order == "given":
        return np.arange(members.size)
    return np.argsort(expected_cost(members), kind="stable")
