"""The QP every backend solves: min 1/2 x' diag(h) x + f' x  s.t.  A_eq x = b_eq,  lb <= x <= ub.

The SQP layer hands over a problem whose variables are scaled so that h = 1 whatever the vessel's units.
A backend may rely on nothing else: if its tolerances depend on row magnitudes (OSQP), it normalises.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass
class QPProblem:
    h: Array  # (n,) diagonal of the Hessian, > 0
    f: Array  # (n,)
    a_eq: Array  # (p, n)
    b_eq: Array  # (p,)
    lb: Array  # (n,)
    ub: Array  # (n,)


@dataclass
class QPSolution:
    x: Array
    ok: bool
    status: str
    iterations: int


class QPBackend(Protocol):
    name: str

    def solve(self, problem: QPProblem) -> QPSolution: ...
