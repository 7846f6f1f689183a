"""The QP of one SQP step: its solutions satisfy the KKT conditions, for every backend, and the step
matches the paper's linearisation (9)."""

from __future__ import annotations

import numpy as np
import pytest

from thrustalloc import Allocator, load_vessel
from thrustalloc.bench import commands, reference_solution
from thrustalloc.effectiveness import effectiveness
from thrustalloc.qp import BACKENDS, QPProblem, make_backend


def kkt_residual(p: QPProblem, x: np.ndarray) -> dict[str, float]:
    """Largest violation of each KKT condition of min 1/2 x'Hx + f'x, A x = b, lb <= x <= ub."""
    n = x.size
    tol = 1e-7 * max(1.0, float(np.abs(x).max()))
    at_lo = x <= p.lb + tol
    at_hi = x >= p.ub - tol
    free = ~(at_lo | at_hi)
    grad = p.h * x + p.f
    # Multipliers of the equality rows from the free variables (least squares), then bound multipliers.
    lam, *_ = np.linalg.lstsq(p.a_eq[:, free].T, grad[free], rcond=None)
    mu = grad - p.a_eq.T @ lam  # = multiplier of the active bound (>= 0 at lb, <= 0 at ub)
    return {
        "primal_eq": float(np.abs(p.a_eq @ x - p.b_eq).max()),
        "primal_bounds": float(max(np.max(p.lb - x), np.max(x - p.ub), 0.0)),
        "stationarity": float(np.abs(mu[free]).max()) if free.any() else 0.0,
        "dual_sign": float(max(np.max(-mu[at_lo & ~at_hi], initial=0.0), np.max(mu[at_hi & ~at_lo], initial=0.0))),
        "scale": float(max(1.0, np.abs(grad).max(), n)),
    }


def sampled_qps(n_samples: int = 400, every: int = 25) -> list[QPProblem]:
    """QPs exactly as the allocator builds them along the paper's manoeuvre plus a random walk."""
    v = load_vessel()
    alloc = Allocator(v)
    out = []
    for k, tau in enumerate(commands(v, n_samples)):
        if k % every == 0 and k > 0:
            p, _ = alloc.qp(tau)
            out.append(p)
        alloc.step(tau)
    return out


QPS = sampled_qps()


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_solutions_satisfy_kkt(backend: str) -> None:
    solver = make_backend(backend)
    for p in QPS:
        sol = solver.solve(p)
        assert sol.ok, sol.status
        r = kkt_residual(p, sol.x)
        assert r["primal_eq"] < 1e-6, r
        assert r["primal_bounds"] < 1e-6, r
        assert r["stationarity"] < 1e-5 * r["scale"], r
        assert r["dual_sign"] < 1e-5 * r["scale"], r


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_matches_independent_reference(backend: str) -> None:
    solver = make_backend(backend)
    for p in QPS[:8]:
        x = solver.solve(p).x
        ref = reference_solution(p)
        assert np.allclose(x, ref, atol=1e-5 * max(1.0, float(np.abs(ref).max()))), (x - ref)


def test_linearised_constraint_predicts_the_nonlinear_force() -> None:
    """Constraint (9): B(a0) du + d(Bu)/da da approximates B(a0+da)(u0+du) to second order."""
    v = load_vessel()
    rng = np.random.default_rng(3)
    from thrustalloc.effectiveness import force_jacobian

    a0 = rng.uniform(-0.4, 0.4, v.m)
    u0 = rng.uniform(1e4, 9e4, v.m)
    for h in (1e-2, 1e-3):
        da, du = h * rng.normal(size=v.m), 1e5 * h * rng.normal(size=v.m)
        exact = effectiveness(a0 + da, v.x, v.y) @ (u0 + du)
        lin = effectiveness(a0, v.x, v.y) @ (u0 + du) + force_jacobian(a0, u0, v.x, v.y) @ da
        # The error is second order: shrinking the step 10x shrinks it ~100x.
        assert np.abs(exact - lin).max() < 50 * h**2 * 1e5 * (1 + np.abs(v.x).max())
