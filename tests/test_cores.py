"""Every core, and no device waiting for another's slowest member (issue 10, section 3).

One tiny open-loop structure (1 s runs, 5 saved states, chunks of 4) serves every test,
so the chunk function compiles once per loop kind and process.
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import mole_jax
from mole_jax import _sweep
from mole_jax._sweep._batch import ChunkRunner, lockstep_efficiency, loop_steps
from mole_jax._sweep._order import expected_cost

#: Compiles or runs long: left out of the quick tier (tests/conftest.py).
pytestmark = pytest.mark.slow

BASE = {"drive": {"thrust": 5.0, "duration": 1.0}}
NUM_SAVE = 5
CHUNK = 4
# Tolerances are data: a cheap pair and a costly pair of members, costs told apart.
RTOL = [1e-3, 1e-3, 1e-9, 1e-9]
ATOL = [1e-6, 1e-6, 1e-12, 1e-12]
#: Eight members of mixed cost, their given order unlike their cost order.
MIXED = {
    "drive.duration": [1.0, 0.5, 1.0, 0.25, 0.75, 1.0, 0.5, 0.25],
    "solver.rtol": [1e-8, 1e-3, 1e-5, 1e-8, 1e-3, 1e-6, 1e-4, 1e-3],
}

needs_two = pytest.mark.skipif(len(jax.devices()) < 2, reason="needs two or more devices")


def _prepare(axes, **kw):
    return _sweep.prepare(BASE, axes, mode="zip", num_save=NUM_SAVE, chunk_size=CHUNK, **kw)


def _run(sw, loop="per_device"):
    """Every chunk of ``sw`` through a `ChunkRunner`: results by member, and chunk stats."""
    runner = ChunkRunner(sw, loop=loop)
    runner.compile(mole_jax.QuietProgressMeter())
    x = np.empty((sw.size, NUM_SAVE))
    steps = np.empty(sw.size, dtype=int)
    stats = []
    for index in sw.chunks():
        r = runner(index)
        x[index], steps[index] = r.columns["x"], r.num_steps
        assert np.all(r.result == 0) and np.all(r.finite)
        stats.append(r.stats())
    return x, steps, stats, runner


def test_cost_order_equals_given_order():
    given = _prepare(MIXED, order="given")
    cost = _prepare(MIXED, order="cost")
    np.testing.assert_array_equal(given.order, np.arange(8))
    # Sorted by expected cost (a permutation, not the given order), chunks cut along it.
    c = expected_cost(cost.members)
    assert sorted(cost.order) == list(range(8)) and not np.array_equal(cost.order, given.order)
    assert np.all(np.diff(c[cost.order]) >= 0)
    np.testing.assert_array_equal(np.concatenate(cost.chunks()), cost.order)
    x0, s0, _, _ = _run(given)
    x1, s1, stats, _ = _run(cost)
    # Written back by member index: the same sweep, member for member.
    np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s1, s0)
    eff = lockstep_efficiency(stats)
    assert 0 < eff <= 1 and len(stats) == 2
    assert sum(s["member_steps"] for s in stats) == int(s0.sum())
    json.dumps(stats)  # ds.attrs["chunks"] is this list as JSON


def test_per_device_loop_equals_lockstep():
    sw = _prepare({"solver.rtol": RTOL, "solver.atol": ATOL}, order="given")
    x0, s0, st0, lock = _run(sw, loop="lockstep")
    x1, s1, st1, per = _run(sw, loop="per_device")
    np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(s1, s0)
    ndev = len(sw.devices)
    lanes = CHUNK // ndev
    shards = s0.reshape(ndev, lanes).max(axis=1)
    # Each device's loop ran its own shard's slowest member; lockstep ran the chunk's.
    assert st1[0]["loop_steps"] == list(shards)
    assert st0[0]["loop_steps"] == [int(s0.max())] * ndev
    assert st1[0]["lockstep_steps"] == int(shards.sum()) * lanes
    # The same from the members' num_steps alone (what a store keeps).
    assert list(loop_steps(s0, CHUNK, ndev)) == st1[0]["loop_steps"]
    assert list(loop_steps(s0, CHUNK, ndev, "lockstep")) == st0[0]["loop_steps"]
    assert list(loop_steps(s0[:3], CHUNK, 2)) == [s0[:2].max(), s0[2]]  # padded by s0[2]
    if ndev >= 2:
        # The costly pair (device 1) takes far more steps than the cheap pair (device 0):
        # per-device loops save the cheap device's wait, so they do less work.
        assert shards[-1] > 2 * shards[0], shards
        assert st1[0]["lockstep_efficiency"] > st0[0]["lockstep_efficiency"]


def _collectives(hlo: str) -> list[str]:
    ops = ("all-reduce", "all-gather", "collective-permute", "all-to-all", "reduce-scatter")
    return [op for op in ops if f" {op}(" in hlo or f" {op}-start(" in hlo]


@needs_two
def test_per_device_loop_has_no_collectives():
    sw = _prepare({"solver.rtol": RTOL, "solver.atol": ATOL}, order="given")
    per = ChunkRunner(sw, loop="per_device")
    lock = ChunkRunner(sw, loop="lockstep")
    for r in (per, lock):
        r.compile(mole_jax.QuietProgressMeter())
    # The lockstep loop reduces its "any member still running" condition across devices
    # every step; the per-device loops do not talk to each other at all.
    assert "all-reduce" in _collectives(lock.hlo())
    assert _collectives(per.hlo()) == []
    assert " while(" in per.hlo()


def _devices_in_subprocess(**env_set) -> int:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.pop("MOLE_JAX_CPU_DEVICES", None)
    env.update(env_set)
    code = "import mole_jax, jax; mole_jax.setup(); print(len(jax.devices('cpu')))"
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return int(proc.stdout.strip().splitlines()[-1])


def test_one_cpu_device_per_core_once_set_up():
    assert _devices_in_subprocess(JAX_PLATFORMS="cpu") == len(os.sched_getaffinity(0))
    assert _devices_in_subprocess(JAX_PLATFORMS="cpu", MOLE_JAX_CPU_DEVICES="1") == 1
