#!/usr/bin/env python3
"""Independent reference values for the dsmc-can control core.

Writes tests/data/references.json, read by tests/control_reference.rs (the Rust
tests never run Python). Regenerate with

    python3 scripts/gen-references.py            # from the repository root

Sources (none of them is our Rust code):
  * c2d (F, G):        python-control `c2d(ss, h, 'zoh')`
  * G_d:               scipy.signal.cont2discrete with D as the input matrix
  * G0/G1 split:       numerical quadrature (scipy.integrate.quad_vec) of e^{As}B
  * dlqr / lqr:        python-control `dlqr` / `lqr` (scipy Riccati solvers, no slycot)
  * lqrd:              Van Loan integrals by scipy expm + python-control dlqr with N
  * expm samples:      scipy.linalg.expm
  * Riccati cases:     scipy.linalg.solve_discrete_are / solve_continuous_are
  * propagation:       scipy.integrate.solve_ivp (DOP853, rtol 1e-13) of dx/dt = Ax+Bu+Dd
  * Thiran:            exact rational arithmetic (fractions.Fraction) of the defining
                       product formula, plus scipy.signal.group_delay near w = 0
  * equivalent-control eigenvalues: numpy.linalg.eigvals
"""

import json
import platform
import sys
from datetime import datetime, timezone
from fractions import Fraction
from math import comb
from pathlib import Path

import control as ct
import numpy as np
import scipy
from scipy import integrate, signal
from scipy.linalg import block_diag, expm

PLANTS = [
    # name, A, B, C, D, h, tau (split), lqr cases [(Q diag, R)]
    (
        "dc-motor",
        [[-201.0, 0.0], [1.0, 0.0]],
        [1.0, 0.0],
        [0.0, 1.0],
        [1.0, 0.0],
        0.03,
        0.0064,
        [([1000.0, 1000.0], 1.0)],
    ),
    (
        "dc-motor-a11-210",
        [[-210.0, 0.0], [1.0, 0.0]],
        [1.0, 0.0],
        [0.0, 1.0],
        [1.0, 0.0],
        0.03,
        0.012,
        [([1000.0, 1000.0], 1.0)],
    ),
    (
        "wu-chen",
        [[-0.7, 2.0], [0.0, -1.5]],
        [-0.03, -1.0],
        [1.0, 0.0],
        [-0.03, -1.0],
        0.03,
        0.0064,
        [([1000.0, 1000.0], 1.0), ([10.0, 10.0], 1.0), ([1500.0, 1000.0], 1.0)],
    ),
    (
        # Unstable, oscillatory 3-state chain with an unmatched disturbance.
        "three-state",
        [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.5, -2.0, -0.5]],
        [0.0, 0.0, 1.0],
        [1.0, 0.0, 0.0],
        [0.5, 0.0, 1.0],
        0.05,
        0.021,
        [([1.0, 2.0, 3.0], 0.5)],
    ),
]

EXPM_CASES = [
    [[0.0, 1.0], [-1.0, 0.0]],
    [[-201.0 * 0.03, 0.0], [0.03, 0.0]],
    [[0.0, 30.0], [-30.0, 0.0]],  # rotation by 30 rad: many squarings
    [[1.0, 2.0, 3.0], [0.0, 1.0, 4.0], [0.0, 0.0, 1.0]],  # defective
    [[-50.0, 49.0, 0.5], [0.3, -1.0, 2.0], [-7.0, 0.1, -0.2]],
    [[1e-8, 0.0], [2e-9, -3e-8]],
]

# Riccati edge cases for the general solvers (B may have several columns).
RICCATI_CASES = [
    # kind, A, B, Q, R
    ("dare", [[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0], [0.0, 1.0]], [[1.0]]),  # singular A
    ("dare", [[0.0, 1.0], [-1.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0], [0.0, 0.0]], [[0.1]]),  # poles on |z| = 1
    ("dare", [[1.2, 0.5, 0.0], [0.0, 0.9, 0.3], [0.1, 0.0, 1.05]], [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]],
     [[2.0, 0.1, 0.0], [0.1, 1.0, 0.0], [0.0, 0.0, 0.5]], [[1.0, 0.2], [0.2, 3.0]]),  # 2 inputs
    ("care", [[0.0, 1.0], [-4.0, 0.0]], [[0.0], [1.0]], [[1.0, 0.0], [0.0, 0.0]], [[0.01]]),  # poles on jw
    ("care", [[1.0, 2.0, 0.0], [0.0, -3.0, 1.0], [0.5, 0.0, 0.2]], [[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]],
     [[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0]], [[2.0, 0.5], [0.5, 1.0]]),  # 2 inputs
]

# D = N (integer): the product formula is 0/0 there; thiran_exact takes the limit.
THIRAN_CASES = [(2.4, 3), (2.4, 1), (0.5, 1), (1.7, 2), (3.3, 4), (5.5, 6), (1.0, 1), (3.0, 3)]


def mat(x):
    return np.asarray(x, dtype=float)


def eig_sorted(m):
    e = np.linalg.eigvals(m)
    e = sorted(e, key=lambda z: (z.real, z.imag))
    return [float(z.real) for z in e], [float(z.imag) for z in e]


def gamma_quad(a, b, t):
    """∫_0^t e^{As} b ds by adaptive quadrature."""
    if t == 0.0:
        return np.zeros(len(b))
    val, _err = integrate.quad_vec(lambda s: expm(a * s) @ b, 0.0, t, epsabs=1e-16, epsrel=1e-14)
    return val


def lqrd(a, b, q, r, h):
    n, m = b.shape
    zeta = np.block([[a, b], [np.zeros((m, n + m))]])
    qb = block_diag(q, r)
    big = np.block([[-zeta.T, qb], [np.zeros((n + m, n + m)), zeta]]) * h
    e = expm(big)
    p22 = e[n + m :, n + m :]
    p12 = e[: n + m, n + m :]
    qq = p22.T @ p12
    qq = (qq + qq.T) / 2
    f, g = p22[:n, :n], p22[:n, n:]
    return ct.dlqr(f, g, qq[:n, :n], qq[n:, n:], qq[:n, n:])


def lqr_entry(k, s, e_mat):
    re, im = eig_sorted(e_mat)
    return {"k": np.ravel(k).tolist(), "s": np.asarray(s).tolist(), "eig_re": re, "eig_im": im}


def plant_refs(name, a, b, c, d, h, tau, cases):
    a, b, c, d = mat(a), mat(b), mat(c), mat(d)
    bcol, dcol = b.reshape(-1, 1), d.reshape(-1, 1)
    sysc = ct.ss(a, bcol, c.reshape(1, -1), 0)
    sysd = ct.c2d(sysc, h, "zoh")
    f, g = np.asarray(sysd.A), np.asarray(sysd.B).ravel()
    _, gd, *_ = signal.cont2discrete((a, dcol, c.reshape(1, -1), np.zeros((1, 1))), h, "zoh")
    g0 = gamma_quad(a, b, h - tau)
    g1 = expm(a * (h - tau)) @ gamma_quad(a, b, tau)
    out = {
        "name": name,
        "a": a.tolist(),
        "b": b.tolist(),
        "c": c.tolist(),
        "d": d.tolist(),
        "h": h,
        "c2d": {"f": f.tolist(), "g": g.tolist(), "gd": np.ravel(gd).tolist()},
        "split": {"tau": tau, "g0": g0.tolist(), "g1": g1.tolist()},
        "lqr_cases": [],
        "propagate": [],
    }
    for qd, r in cases:
        q = np.diag(qd)
        kd, sd, _ = ct.dlqr(f, g.reshape(-1, 1), q, r)
        kc, sc, _ = ct.lqr(a, bcol, q, r)
        kl, sl, _ = lqrd(a, bcol, q, np.array([[r]]), h)
        kd_row = np.ravel(kd)
        csg = float(kd_row @ g)
        alpha = (tau / h) / (tau / h + 1.0)
        m_eq = f - np.outer(g, (kd_row @ f - alpha * kd_row) / csg)
        eq_re, eq_im = eig_sorted(m_eq)
        out["lqr_cases"].append(
            {
                "q_diag": qd,
                "r": r,
                "dlqr": lqr_entry(kd, sd, f - g.reshape(-1, 1) @ kd.reshape(1, -1)),
                "lqr": lqr_entry(kc, sc, a - bcol @ kc.reshape(1, -1)),
                "lqrd": lqr_entry(kl, sl, f - g.reshape(-1, 1) @ kl.reshape(1, -1)),
                "equivalent": {"alpha": alpha, "cs": kd_row.tolist(), "eig_re": eq_re, "eig_im": eq_im},
            }
        )
    rng = np.random.default_rng(20261215)
    for dt in [0.0, 1e-6, 0.0064, 0.0173, h, 2.7 * h]:
        x0 = rng.normal(size=len(b))
        u, dist = float(rng.normal()), float(rng.normal())
        rhs = lambda _t, x: a @ x + b * u + d * dist  # noqa: E731
        if dt == 0.0:
            x1 = x0
        else:
            sol = integrate.solve_ivp(rhs, (0.0, dt), x0, method="DOP853", rtol=1e-13, atol=1e-15)
            x1 = sol.y[:, -1]
        out["propagate"].append({"x0": x0.tolist(), "u": u, "d": dist, "dt": dt, "x1": list(map(float, x1))})
    return out


def thiran_exact(dd, n):
    d = Fraction(str(dd))
    if d == n:
        # the defining product has 0/0 at D = N; its limit, to ~1e-40 in exact arithmetic
        d += Fraction(1, 10**40)
    coeffs = []
    for k in range(n + 1):
        p = Fraction(1)
        for i in range(n + 1):
            p *= (d - n + i) / (d - n + k + i)
        coeffs.append((-1) ** k * comb(n, k) * p)
    return [float(x) for x in coeffs]


def thiran_refs():
    out = []
    for dd, n in THIRAN_CASES:
        den = thiran_exact(dd, n)
        num = den[::-1]
        _, gd = signal.group_delay((num, den), w=[1e-6])
        out.append({"d": dd, "order": n, "den": den, "group_delay_near_dc": float(gd[0])})
    return out


def main():
    root = Path(__file__).resolve().parent.parent
    refs = {
        "provenance": {
            "generator": "scripts/gen-references.py",
            "command": "python3 scripts/gen-references.py",
            "generated_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "control": ct.__version__,
            "notes": "c2d/dlqr/lqr from python-control; split by quadrature; propagation by "
            "solve_ivp; Thiran by exact rationals. Matrices are row-major nested lists.",
        },
        "plants": [plant_refs(*p) for p in PLANTS],
        "expm": [{"a": a, "e": expm(mat(a)).tolist()} for a in EXPM_CASES],
        "riccati": [
            {
                "kind": kind, "a": a, "b": b, "q": q, "r": r,
                "x": (scipy.linalg.solve_discrete_are if kind == "dare" else scipy.linalg.solve_continuous_are)(
                    mat(a), mat(b), mat(q), mat(r)).tolist(),
            }
            for kind, a, b, q, r in RICCATI_CASES
        ],
        "thiran": thiran_refs(),
        "matlab_thiran_2_4": {
            "source": "MathWorks documentation, thiran(2.4, 1): tau = 2.4 s, Ts = 1 s, order ceil(2.4) = 3",
            "den": [1.0, 0.5294, -0.04813, 0.004159],
        },
    }
    path = root / "tests" / "data" / "references.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(refs, indent=1) + "\n")
    print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
