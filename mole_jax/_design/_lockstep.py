"""Several optimisations at once, their evaluations batched: SLSQP in lockstep.

SciPy's SLSQP asks for one point at a time. Several independent optimisations (the starts
of a multi-start design, the points of a Pareto front) each run in a thread of their own
(a *lane*); a lane that asks for a point waits until every lane still running has asked
for one, and then one call of the batched program (`DesignProblem.evaluate_lanes`, one
vmapped solve of every lane's scenarios) answers them all. A lane that finishes leaves
the batch; the batch keeps its shape (finished lanes are filled with a running lane's
point), so one program serves the whole run. The work is in the compiled program, which
releases the interpreter lock; the threads only wait.
"""

import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from ._problem import DesignProblem, Evaluation


def lockstep(problem: DesignProblem, jobs: list[Callable[[Callable], Any]]) -> list[Any]:
    """Run ``job(evaluate)`` for every job, each in its own lane, where ``evaluate(u,
    temps) -> Evaluation`` is that lane's view of the batched program; returns the jobs'
    results in order. An exception in a job is raised here, after every lane has ended."""
    n = len(jobs)
    cond = threading.Condition()
    pending: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    answers: dict[int, Evaluation] = {}
    state = {"active": n, "generation": 0, "error": None}

    def flush() -> None:  # with ``cond`` held, once every running lane has asked
        lanes = sorted(pending)
        us = np.stack([pending[lane][0] for lane in lanes])
        temps = np.stack([pending[lane][1] for lane in lanes])
        fill = n - len(lanes)
        if fill:
            us = np.concatenate([us, np.repeat(us[:1], fill, axis=0)])
            temps = np.concatenate([temps, np.repeat(temps[:1], fill, axis=0)])
        try:
            evaluations = problem.evaluate_lanes(us, temps)
            for i, lane in enumerate(lanes):
                answers[lane] = evaluations[i]
        except BaseException as e:  # noqa: BLE001 (handed to every waiting lane)
            state["error"] = e
        pending.clear()
        state["generation"] += 1
        cond.notify_all()

    def lane_view(lane: int) -> Callable[[Any, Any], Evaluation]:
        def evaluate(u, temps) -> Evaluation:
            with cond:
                if state["error"] is not None:
                    raise state["error"]
                pending[lane] = (np.asarray(u, float), np.asarray(temps, float))
                generation = state["generation"]
                if len(pending) == state["active"]:
                    flush()
                while state["generation"] == generation:
                    cond.wait()
                if state["error"] is not None:
                    raise state["error"]
                return answers.pop(lane)

        return evaluate

    results: list[Any] = [None] * n
    errors: list[BaseException | None] = [None] * n

    def work(lane: int) -> None:
        try:
            results[lane] = jobs[lane](lane_view(lane))
        except BaseException as e:  # noqa: BLE001 (raised in the caller's thread)
            errors[lane] = e
        finally:
            with cond:
                state["active"] -= 1
                if pending and len(pending) == state["active"]:
                    flush()

    threads = [
        threading.Thread(target=work, args=(lane,), name=f"mole_jax-lane{lane}", daemon=True)
        for lane in range(n)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for e in errors:
        if e is not None:
            raise e
    return results
