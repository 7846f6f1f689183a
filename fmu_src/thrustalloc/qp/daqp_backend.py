"""DAQP (dual active-set): exact active set, microseconds for this size."""

from __future__ import annotations

import ctypes

import daqp
import numpy as np

from .base import QPProblem, QPSolution

_EXIT = {1: "optimal", 2: "soft_optimal", -1: "infeasible", -2: "cycling", -3: "unbounded",
         -4: "iteration_limit", -5: "nonconvex", -6: "initial_infeasible"}


class DaqpBackend:
    name = "daqp"

    def __init__(self) -> None:
        self._n = -1
        self._sense = np.zeros(0, dtype=ctypes.c_int)

    def solve(self, problem: QPProblem) -> QPSolution:
        n, p = problem.h.size, problem.b_eq.size
        if n != self._n:
            self._n = n
            # Simple bounds first (interpreted as bounds because b has more entries than A rows),
            # then the equality rows of constraint (9).
            self._sense = np.concatenate([np.zeros(n), np.full(p, 5)]).astype(ctypes.c_int)
        bu = np.concatenate([problem.ub, problem.b_eq])
        bl = np.concatenate([problem.lb, problem.b_eq])
        x, _fval, exitflag, info = daqp.solve(
            np.diag(problem.h), problem.f, problem.a_eq, bu, bl, self._sense.copy()
        )
        x = np.asarray(x, dtype=float)
        ok = exitflag == 1 and bool(np.all(np.isfinite(x)))
        return QPSolution(x, ok, _EXIT.get(int(exitflag), f"exitflag {exitflag}"), int(info["iterations"]))
