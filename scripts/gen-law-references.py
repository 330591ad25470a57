#!/usr/bin/env python3
"""Reference values for tests/control_laws.rs, computed independently with
scipy / python-control from the thesis's printed matrix forms.

Writes tests/data/laws_reference.json. Run from the repository root:
    python3 scripts/gen-law-references.py
"""
import json
import math
import numpy as np
import scipy.linalg as sla
import control

def zoh(A, B, dt):
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    E = sla.expm(M * dt)
    return E[:n, :n], E[:n, n]

def split(A, B, h, tau):
    """x(k+1) = F x + G_old u_old + G_new u_new, u_old on [0,tau), u_new on [tau,h)."""
    Ph, _ = zoh(A, B, h)
    Pr, Gr = zoh(A, B, h - tau)      # e^{A(h-tau)}, int_0^{h-tau}
    _, Gt = zoh(A, B, tau)
    return Pr @ Gt, Gr

plants = {
    "dc-motor": (np.array([[-201.0, 0.0], [1.0, 0.0]]), np.array([1.0, 0.0]), np.array([0.0, 1.0])),
    "wu-chen": (np.array([[-0.7, 2.0], [0.0, -1.5]]), np.array([-0.03, -1.0]), np.array([1.0, 0.0])),
}
out = {"generator": "scripts/gen-law-references.py", "plants": {}}
h = 0.03
for name, (A, B, C) in plants.items():
    F, G = zoh(A, B, h)
    K, _, _ = control.dlqr(F, G.reshape(-1, 1), np.diag([1000.0, 1000.0]), np.array([[1.0]]))
    Cs = np.asarray(K).ravel()
    p = {"A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "h": h,
         "F": F.tolist(), "G": G.tolist(), "Cs": Cs.tolist()}
    # split for a total delay of 0.4 h (predictor test)
    tau = 0.4 * h
    Gold, Gnew = split(A, B, h, tau)
    p["split_tau"] = tau
    p["G_old"] = Gold.tolist()
    p["G_new"] = Gnew.tolist()
    # multirate estimator, Lambda = 3 (5.6)
    lam = 3
    Fz, Gz = zoh(A, B, h / lam)
    Z0 = np.vstack([C @ np.linalg.matrix_power(Fz, j) for j in range(lam)])
    X0 = np.array([C @ sum((np.linalg.matrix_power(Fz, i) @ Gz for i in range(j)), np.zeros(2)) for j in range(lam)])
    Hy = F @ np.linalg.inv(Z0.T @ Z0) @ Z0.T
    Hu = G - Hy @ X0
    p["lambda"] = lam
    p["F_zeta"] = Fz.tolist()
    p["G_zeta"] = Gz.tolist()
    p["H_y"] = Hy.tolist()
    p["H_u"] = Hu.tolist()
    out["plants"][name] = p

# ---- law sequences from the printed matrix forms (sign-corrected) ----
def sgn(v):
    return float(np.sign(v))

def seq_inputs():
    xs = [[0.5, -1.0], [0.2, -0.7], [-0.1, -0.4], [0.05, -0.1], [0.0, 0.02]]
    taus = [0.0064, 0.012, 0.003, 0.014, 0.0]
    return xs, taus

def law_gao(F, G, Cs, q, eps, xs, taus, thiran=True):
    M = Cs @ F
    CsG = Cs @ G
    xprev = np.zeros(2)
    us = []
    for x, t in zip(xs, taus):
        x = np.array(x)
        a = (t / h) / (t / h + 1) if thiran else 0.0
        N = a * Cs
        s = Cs @ x - a * Cs @ xprev          # (3.10)
        u = -(1 / CsG) * (M @ x - N @ x - (1 - q * h) * s + eps * h * sgn(s))  # (3.19)
        us.append([u, s])
        xprev = x
    return us

def law_bart(F, G, Cs, psi, xs, taus, d1=0.0):
    H = Cs @ F
    CsG = Cs @ G
    xprev = np.zeros(2)
    us = []
    for x, t in zip(xs, taus):
        x = np.array(x)
        a = (t / h) / (t / h + 1)
        I = a * Cs
        s = Cs @ x - a * Cs @ xprev
        J = 1 - psi / (psi + abs(s))
        u = -(1 / CsG) * (H @ x - I @ x - J * s) - d1    # (4.1) with d_s, d unknown
        us.append([u, s])
        xprev = x
    return us

def law_random(F, G, Cs, psi, abar, xs, taus):
    CsG = Cs @ G
    x1 = np.zeros(2); x2 = np.zeros(2)
    us = []
    for x, t in zip(xs, taus):
        x = np.array(x)
        c = (t / h) / (t / h + 1)
        xc = Cs @ x - c * Cs @ x1
        xc1 = Cs @ x1 - c * Cs @ x2
        s = (1 - abar) * xc + abar * xc1            # (6.23)
        H = (1 - abar) * (Cs @ F); I = c * (1 - abar) * Cs; K = abar * Cs; L = c * abar * Cs
        J = 1 - psi / (psi + abs(s))
        u = -(1 / CsG) / (1 - abar) * (H @ x - I @ x + K @ x - L @ x1 - J * s)   # (6.31)
        us.append([u, s])
        x2 = x1; x1 = x
    return us

def law_multirate(p, psi, ys, taus, u0=0.0):
    F = np.array(p["F"]); G = np.array(p["G"]); Cs = np.array(p["Cs"])
    Hy = np.array(p["H_y"]); Hu = np.array(p["H_u"])
    H = Cs @ F; CsG = Cs @ G
    xh_prev = np.zeros(2); uprev = u0
    us = []
    for y, t in zip(ys, taus):
        a = (t / h) / (t / h + 1)
        I = a * Cs
        xh = Hy @ np.array(y) + Hu * uprev           # (5.6), H_d d omitted
        s = Cs @ xh - a * Cs @ xh_prev               # (5.7)
        J = 1 - psi / (psi + abs(s))
        Hdy = (H - I) @ Hy; Hud = (H - I) @ Hu
        u = -(1 / CsG) * (Hdy @ np.array(y) + Hud * uprev - J * s)   # (5.16)
        us.append([u, s])
        xh_prev = xh; uprev = u
    return us

xs, taus = seq_inputs()
seqs = {"xs": xs, "taus": taus}
dc = out["plants"]["dc-motor"]; wc = out["plants"]["wu-chen"]
F = np.array(dc["F"]); G = np.array(dc["G"]); Cs = np.array(dc["Cs"])
seqs["gao_dc_q30_eps2000"] = law_gao(F, G, Cs, 30.0, 2000.0, xs, taus)
seqs["conventional_dc_q30_eps2000"] = law_gao(F, G, Cs, 30.0, 2000.0, xs, taus, thiran=False)
F = np.array(wc["F"]); G = np.array(wc["G"]); Cs = np.array(wc["Cs"])
seqs["bart_wc_psi100"] = law_bart(F, G, Cs, 100.0, xs, taus)
seqs["bart_wc_psi100_d1"] = law_bart(F, G, Cs, 100.0, xs, taus, d1=0.25)
seqs["random_wc_psi10_abar03"] = law_random(F, G, Cs, 10.0, 0.3, xs, taus)
ys = [[0.5, 0.45, 0.41], [0.38, 0.35, 0.3], [0.27, 0.2, 0.18], [0.1, 0.05, 0.0], [-0.02, -0.03, -0.01]]
seqs["ys"] = ys
seqs["multirate_wc_psi100"] = law_multirate(wc, 100.0, ys, taus)
out["sequences"] = seqs

# ---- exact propagation with a piecewise-constant input (predictor) ----
A, B, _ = plants["dc-motor"]
x0 = np.array([1.0, 0.5])
# inputs: u=2 acting from before t=0; u=-3 from t=0.004; u=5 from t=0.02; horizon 0.025
x = x0.copy()
for (dt, u) in [(0.004, 2.0), (0.016, -3.0), (0.005, 5.0)]:
    Ph, Gh = zoh(A, B, dt)
    x = Ph @ x + Gh * u
out["propagation"] = {"x0": x0.tolist(), "segments": [[0.004, 2.0], [0.016, -3.0], [0.005, 5.0]], "x": x.tolist()}

# ---- Thiran order 3, D = 2.4 (MATLAB thiran(2.4,3) doc) ----
def thiran(D, N):
    return [(-1) ** k * math.comb(N, k) * math.prod((D - N + i) / (D - N + k + i) for i in range(N + 1)) for k in range(N + 1)]
out["thiran_2_4_order3"] = thiran(2.4, 3)

with open("tests/data/laws_reference.json", "w") as f:
    json.dump(out, f, indent=1)
print("wrote tests/data/laws_reference.json")
