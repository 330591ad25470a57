//! Linear-quadratic regulators and the thesis's LQR sliding gain C_s.
//!
//! * [`dare`] — discrete algebraic Riccati equation by the structure-preserving
//!   doubling algorithm (Chu, Fan & Lin 2005), polished by Hewer–Newton steps.
//! * [`care`] — continuous ARE by the matrix sign function of the Hamiltonian
//!   (Roberts 1971, determinant scaling), polished by Kleinman–Newton steps.
//! * [`dlqr`], [`lqr`] — gains K, Riccati solution S and closed-loop eigenvalues, as
//!   python-control's `dlqr`/`lqr` return them; [`lqrd`] is MATLAB's `lqrd`
//!   (discrete gain for the continuous cost, Van Loan integrals).
//! * [`sliding_gain`] — C_s = K: the thesis takes the sliding gain equal to the LQR
//!   state-feedback row (§2.3.2 after (2.18); §3.4 "calculated using discrete LQR").
//! * [`equivalent_control_eigs`] — eigenvalues of the linear part of the loop.
//!
//! Every result is checked: residual of the Riccati equation and stability of the
//! closed loop; failures are errors, not garbage numbers.
//!
//! What reproduces the printed gains (details in docs/thesis-notes.md): the DC-motor
//! C_s = [2.5156 31.6288] is the *continuous* [`lqr`] with A₁₁ = −210 (we get
//! [2.5165 31.6228]); the Wu–Chen C_s = [−1.77 −2.766] is [`lqrd`] (or, to 0.1 %,
//! [`dlqr`]) with Q = diag(10, 10), i.e. Q/R a hundred times smaller than printed.

use super::discretize::{DiscretizeError, expm};
use super::model::StateSpace;
use nalgebra::{Complex, DMatrix, DVector, RowDVector};

/// Why an LQR problem was refused or has no (stabilising) solution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LqrError {
    #[error("{what}: expected {expected}, got {rows} x {cols}")]
    Shape {
        what: &'static str,
        expected: String,
        rows: usize,
        cols: usize,
    },
    #[error("{0} contains NaN or infinity")]
    NonFinite(&'static str),
    #[error("Q must be symmetric positive semi-definite")]
    QNotPsd,
    #[error("R must be symmetric positive definite (r > 0 for one input); got {0}")]
    RNotPd(String),
    #[error(
        "no stabilising Riccati solution ({0}); check that (A, B) is stabilisable and \
         (Q, A) detectable"
    )]
    NoSolution(String),
    #[error("sliding gain makes Cs G = {0:e} (must be non-zero for the DSMC laws)")]
    SingularCsG(f64),
    #[error("alpha must be finite; got {0}")]
    Alpha(f64),
    #[error(transparent)]
    Discretize(#[from] DiscretizeError),
}

/// Result of an LQR design: u = −K x.
#[derive(Debug, Clone, PartialEq)]
pub struct LqrSolution {
    /// Gain row K (1×n).
    pub k: RowDVector<f64>,
    /// Stabilising Riccati solution S (n×n, symmetric).
    pub s: DMatrix<f64>,
    /// Closed-loop eigenvalues of A − B K (F − G K), sorted by real then imaginary part.
    pub eig: Vec<Complex<f64>>,
}

/// Diagonal weight matrix, e.g. `q_diag(&[1000.0, 1000.0])`.
pub fn q_diag(d: &[f64]) -> DMatrix<f64> {
    DMatrix::from_diagonal(&DVector::from_column_slice(d))
}

/// Eigenvalues sorted by (re, im); a bounded Schur iteration, so never hangs.
fn sorted_eigs(m: &DMatrix<f64>) -> Result<Vec<Complex<f64>>, LqrError> {
    if !m.iter().all(|v| v.is_finite()) {
        return Err(LqrError::NoSolution(
            "closed-loop matrix is not finite".into(),
        ));
    }
    let schur = nalgebra::linalg::Schur::try_new(m.clone(), f64::EPSILON, 100_000)
        .ok_or_else(|| LqrError::NoSolution("eigenvalue iteration did not converge".into()))?;
    let mut e: Vec<Complex<f64>> = schur.complex_eigenvalues().iter().copied().collect();
    e.sort_by(|a, b| a.re.total_cmp(&b.re).then(a.im.total_cmp(&b.im)));
    Ok(e)
}

fn shape(what: &'static str, m: &DMatrix<f64>, r: usize, c: usize) -> Result<(), LqrError> {
    if m.shape() != (r, c) {
        return Err(LqrError::Shape {
            what,
            expected: format!("{r} x {c}"),
            rows: m.nrows(),
            cols: m.ncols(),
        });
    }
    if m.iter().any(|x| !x.is_finite()) {
        return Err(LqrError::NonFinite(what));
    }
    Ok(())
}

fn check_problem(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<(), LqrError> {
    let n = a.nrows();
    if n == 0 {
        return Err(LqrError::Shape {
            what: "A",
            expected: "n x n, n >= 1".into(),
            rows: 0,
            cols: 0,
        });
    }
    shape("A", a, n, n)?;
    let m = b.ncols();
    shape("B", b, n, m)?;
    shape("Q", q, n, n)?;
    shape("R", r, m, m)?;
    let qn = q.norm().max(1.0);
    if (q - q.transpose()).norm() > 1e-12 * qn {
        return Err(LqrError::QNotPsd);
    }
    if q.clone()
        .symmetric_eigen()
        .eigenvalues
        .iter()
        .any(|&l| l < -1e-10 * qn)
    {
        return Err(LqrError::QNotPsd);
    }
    if (r - r.transpose()).norm() > 1e-12 * r.norm().max(1.0) || r.clone().cholesky().is_none() {
        return Err(LqrError::RNotPd(format!("{}", r.transpose())));
    }
    Ok(())
}

fn inv(m: &DMatrix<f64>, what: &str) -> Result<DMatrix<f64>, LqrError> {
    m.clone()
        .try_inverse()
        .filter(|x| x.iter().all(|v| v.is_finite()))
        .ok_or_else(|| LqrError::NoSolution(format!("{what} is singular")))
}

fn sym(x: DMatrix<f64>) -> DMatrix<f64> {
    (&x + x.transpose()) * 0.5
}

/// Solve M vec(X) = vec(W) for the Kronecker operator M (n² × n²; n ≤ 8 → 64 × 64).
fn kron_solve(op: DMatrix<f64>, w: &DMatrix<f64>) -> Result<DMatrix<f64>, LqrError> {
    let n = w.nrows();
    let rhs = DVector::from_column_slice(w.as_slice());
    let x = op
        .lu()
        .solve(&rhs)
        .ok_or_else(|| LqrError::NoSolution("Lyapunov/Stein operator is singular".into()))?;
    Ok(sym(DMatrix::from_column_slice(n, n, x.as_slice())))
}

/// Discrete ARE  X = AᵀXA − AᵀXB (R + BᵀXB)⁻¹ BᵀXA + Q  (stabilising solution).
///
/// General B (n×m), R (m×m). Errors on bad shapes, non-finite data, Q not PSD, R not
/// PD, or when no stabilising solution exists (residual or spectral-radius check).
pub fn dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DMatrix<f64>, LqrError> {
    check_problem(a, b, q, r)?;
    let n = a.nrows();
    let id = DMatrix::<f64>::identity(n, n);
    // Structure-preserving doubling: A_k → 0, H_k → X quadratically.
    let g0 = b * inv(r, "R")? * b.transpose();
    let (mut ak, mut gk, mut hk) = (a.clone(), g0, q.clone());
    let mut converged = false;
    for _ in 0..200 {
        let w = inv(&(&id + &gk * &hk), "I + G H in the doubling iteration")?;
        let wa = &w * &ak;
        let a_next = &ak * &wa;
        let g_next = sym(&gk + &ak * &w * &gk * ak.transpose());
        let h_next = sym(&hk + ak.transpose() * &hk * &wa);
        let change = (&h_next - &hk).norm();
        ak = a_next;
        gk = g_next;
        hk = h_next;
        if !hk.iter().all(|v| v.is_finite()) {
            return Err(LqrError::NoSolution("doubling iteration diverged".into()));
        }
        if change <= 1e-15 * hk.norm().max(1e-300) {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(LqrError::NoSolution(
            "doubling iteration did not converge".into(),
        ));
    }
    // Hewer–Newton polish: X = Acl' X Acl + Q + K' R K.
    let mut x = hk;
    for _ in 0..2 {
        let k = inv(&(r + b.transpose() * &x * b), "R + B'XB")? * b.transpose() * &x * a;
        let acl = a - b * &k;
        let w = q + k.transpose() * r * &k;
        let op = DMatrix::identity(n * n, n * n) - acl.transpose().kronecker(&acl.transpose());
        x = kron_solve(op, &w)?;
    }
    let k = inv(&(r + b.transpose() * &x * b), "R + B'XB")? * b.transpose() * &x * a;
    let res = a.transpose() * &x * a - &x - a.transpose() * &x * b * &k + q;
    let scale = q.norm() + (a.transpose() * &x * a).norm() + x.norm();
    if res.norm() > 1e-9 * scale.max(1e-300) {
        return Err(LqrError::NoSolution(format!(
            "relative residual {:e}",
            res.norm() / scale
        )));
    }
    let rho = sorted_eigs(&(a - b * &k))?
        .iter()
        .map(|z| z.norm())
        .fold(0.0, f64::max);
    if rho >= 1.0 {
        return Err(LqrError::NoSolution(format!(
            "closed-loop spectral radius {rho}"
        )));
    }
    Ok(x)
}

/// Continuous ARE  AᵀX + XA − XBR⁻¹BᵀX + Q = 0  (stabilising solution).
///
/// Same checks as [`dare`]; the Hamiltonian must have no imaginary-axis eigenvalues.
pub fn care(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<DMatrix<f64>, LqrError> {
    check_problem(a, b, q, r)?;
    let n = a.nrows();
    let rinv = inv(r, "R")?;
    let g = b * &rinv * b.transpose();
    let mut z = DMatrix::<f64>::zeros(2 * n, 2 * n);
    z.view_mut((0, 0), (n, n)).copy_from(a);
    z.view_mut((0, n), (n, n)).copy_from(&(-&g));
    z.view_mut((n, 0), (n, n)).copy_from(&(-q));
    z.view_mut((n, n), (n, n)).copy_from(&(-a.transpose()));
    // Matrix sign function, Newton iteration with determinant scaling.
    let mut converged = false;
    for _ in 0..100 {
        let lu = z.clone().lu();
        let logdet: f64 = lu.u().diagonal().iter().map(|d| d.abs().ln()).sum();
        if !logdet.is_finite() {
            return Err(LqrError::NoSolution(
                "Hamiltonian has imaginary-axis eigenvalues".into(),
            ));
        }
        let c = (-logdet / (2 * n) as f64).exp();
        let zi = lu
            .try_inverse()
            .ok_or_else(|| LqrError::NoSolution("sign iteration hit a singular matrix".into()))?;
        let next = (&z * c + zi / c) * 0.5;
        let change = (&next - &z).norm();
        z = next;
        if !z.iter().all(|v| v.is_finite()) {
            return Err(LqrError::NoSolution("sign iteration diverged".into()));
        }
        if change <= 1e-13 * z.norm() {
            converged = true;
            break;
        }
    }
    if !converged {
        return Err(LqrError::NoSolution(
            "sign iteration did not converge".into(),
        ));
    }
    // [W12; W22 + I] X = −[W11 + I; W21]  (stable subspace spanned by [I; X]).
    let idn = DMatrix::<f64>::identity(n, n);
    let mut lhs = DMatrix::<f64>::zeros(2 * n, n);
    lhs.view_mut((0, 0), (n, n))
        .copy_from(&z.view((0, n), (n, n)));
    lhs.view_mut((n, 0), (n, n))
        .copy_from(&(z.view((n, n), (n, n)) + &idn));
    let mut rhs = DMatrix::<f64>::zeros(2 * n, n);
    rhs.view_mut((0, 0), (n, n))
        .copy_from(&(-(z.view((0, 0), (n, n)) + &idn)));
    rhs.view_mut((n, 0), (n, n))
        .copy_from(&(-z.view((n, 0), (n, n))));
    // Bounded: nalgebra's unbounded SVD never returns on a non-finite matrix.
    let mut x = sym(lhs
        .try_svd(true, true, f64::EPSILON, 10_000)
        .ok_or_else(|| LqrError::NoSolution("the SVD did not converge".into()))?
        .solve(&rhs, 1e-14)
        .map_err(|e| LqrError::NoSolution(format!("least squares: {e}")))?);
    // Kleinman–Newton polish: Acl' X + X Acl = −(Q + K' R K).
    for _ in 0..2 {
        let k = &rinv * b.transpose() * &x;
        let acl = a - b * &k;
        let w = -(q + k.transpose() * r * &k);
        let idk = DMatrix::<f64>::identity(n, n);
        let op = idk.kronecker(&acl.transpose()) + acl.transpose().kronecker(&idk);
        x = kron_solve(op, &w)?;
    }
    let res = a.transpose() * &x + &x * a - &x * &g * &x + q;
    let scale = q.norm() + 2.0 * (a.transpose() * &x).norm() + (&x * &g * &x).norm();
    if res.norm() > 1e-9 * scale.max(1e-300) {
        return Err(LqrError::NoSolution(format!(
            "relative residual {:e}",
            res.norm() / scale
        )));
    }
    let k = &rinv * b.transpose() * &x;
    if sorted_eigs(&(a - b * &k))?.iter().any(|z| z.re >= 0.0) {
        return Err(LqrError::NoSolution("closed loop not Hurwitz".into()));
    }
    Ok(x)
}

fn check_r(r: f64) -> Result<DMatrix<f64>, LqrError> {
    if r.is_finite() && r > 0.0 {
        Ok(DMatrix::from_element(1, 1, r))
    } else {
        Err(LqrError::RNotPd(format!("{r}")))
    }
}

fn col(g: &DVector<f64>) -> DMatrix<f64> {
    DMatrix::from_column_slice(g.len(), 1, g.as_slice())
}

/// Discrete LQR for x(k+1) = F x + G u, cost Σ xᵀQx + r u²:
/// K = (r + GᵀSG)⁻¹ GᵀSF (python-control `dlqr(F, G, Q, R)`).
pub fn dlqr(
    f: &DMatrix<f64>,
    g: &DVector<f64>,
    q: &DMatrix<f64>,
    r: f64,
) -> Result<LqrSolution, LqrError> {
    let rm = check_r(r)?;
    let b = col(g);
    let s = dare(f, &b, q, &rm)?;
    let k = inv(&(&rm + b.transpose() * &s * &b), "R + G'SG")? * b.transpose() * &s * f;
    let eig = sorted_eigs(&(f - &b * &k))?;
    Ok(LqrSolution {
        k: RowDVector::from_row_slice(k.as_slice()),
        s,
        eig,
    })
}

/// Continuous LQR for dx/dt = A x + B u, cost ∫ xᵀQx + r u²: K = r⁻¹ BᵀS
/// (python-control `lqr(A, B, Q, R)`).
pub fn lqr(
    a: &DMatrix<f64>,
    b: &DVector<f64>,
    q: &DMatrix<f64>,
    r: f64,
) -> Result<LqrSolution, LqrError> {
    let rm = check_r(r)?;
    let bm = col(b);
    let s = care(a, &bm, q, &rm)?;
    let k = bm.transpose() * &s / r;
    let eig = sorted_eigs(&(a - &bm * &k))?;
    Ok(LqrSolution {
        k: RowDVector::from_row_slice(k.as_slice()),
        s,
        eig,
    })
}

/// MATLAB `lqrd(A, B, Q, R, h)`: the discrete gain that minimises the *continuous*
/// cost ∫ xᵀQx + r u² under ZOH at period h. The sampled cost has weights
/// [Q_d N_d; N_dᵀ R_d] = ∫₀ʰ Φ(t)ᵀ blkdiag(Q, r) Φ(t) dt, Φ = exp([[A, B], [0, 0]] t),
/// computed by one exponential (Van Loan 1978); then a DARE with cross term.
/// `eig` are those of F − G K.
pub fn lqrd(sys: &StateSpace, h: f64, q: &DMatrix<f64>, r: f64) -> Result<LqrSolution, LqrError> {
    check_r(r)?;
    let n = sys.n();
    shape("Q", q, n, n)?;
    if !h.is_finite() || h <= 0.0 {
        return Err(DiscretizeError::Period(h).into());
    }
    let m = n + 1;
    let mut zeta = DMatrix::<f64>::zeros(m, m);
    zeta.view_mut((0, 0), (n, n)).copy_from(&sys.a);
    zeta.view_mut((0, n), (n, 1)).copy_from(&sys.b);
    let mut qb = DMatrix::<f64>::zeros(m, m);
    qb.view_mut((0, 0), (n, n)).copy_from(q);
    qb[(n, n)] = r;
    let mut big = DMatrix::<f64>::zeros(2 * m, 2 * m);
    big.view_mut((0, 0), (m, m)).copy_from(&(-zeta.transpose()));
    big.view_mut((0, m), (m, m)).copy_from(&qb);
    big.view_mut((m, m), (m, m)).copy_from(&zeta);
    let e = expm(&(big * h))?;
    let p22 = e.view((m, m), (m, m)).into_owned();
    let p12 = e.view((0, m), (m, m)).into_owned();
    let qq = sym(p22.transpose() * p12);
    let f = p22.view((0, 0), (n, n)).into_owned();
    let g = p22.view((0, n), (n, 1)).into_owned();
    let qd = qq.view((0, 0), (n, n)).into_owned();
    let nd = qq.view((0, n), (n, 1)).into_owned();
    let rd = DMatrix::from_element(1, 1, qq[(n, n)]);
    // Remove the cross term: Ã = F − G Rd⁻¹ Ndᵀ, Q̃ = Qd − Nd Rd⁻¹ Ndᵀ.
    let rdi = inv(&rd, "R_d")?;
    let at = &f - &g * &rdi * nd.transpose();
    let qt = sym(&qd - &nd * &rdi * nd.transpose());
    let s = dare(&at, &g, &qt, &rd)?;
    let k = inv(&(&rd + g.transpose() * &s * &g), "R_d + G'SG")?
        * (g.transpose() * &s * &f + nd.transpose());
    let eig = sorted_eigs(&(&f - &g * &k))?;
    Ok(LqrSolution {
        k: RowDVector::from_row_slice(k.as_slice()),
        s,
        eig,
    })
}

/// How the sliding gain C_s is obtained from LQR.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GainMethod {
    /// Discrete LQR on (F, G) — what the thesis says it does (§3.4, §3.6.2).
    Dlqr,
    /// Continuous LQR on (A, B) — what reproduces the printed DC-motor C_s.
    Lqr,
    /// MATLAB lqrd (continuous cost, sampled) — closest to the printed Wu–Chen C_s.
    Lqrd,
}

impl GainMethod {
    /// Parse `dlqr` / `lqr` / `lqrd`.
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "dlqr" => Some(Self::Dlqr),
            "lqr" => Some(Self::Lqr),
            "lqrd" => Some(Self::Lqrd),
            _ => None,
        }
    }
}

/// Sliding gain C_s = K of the chosen LQR design (thesis §2.3.2, §3.4: C_s is the LQR
/// gain row; the surface is s = C_s x). Errors if C_s G = 0 (the laws divide by it).
pub fn sliding_gain(
    sys: &StateSpace,
    h: f64,
    q: &DMatrix<f64>,
    r: f64,
    method: GainMethod,
) -> Result<RowDVector<f64>, LqrError> {
    let disc = super::discretize::c2d(sys, h)?;
    let k = match method {
        GainMethod::Dlqr => dlqr(&disc.f, &disc.g, q, r)?.k,
        GainMethod::Lqr => lqr(&sys.a, &sys.b, q, r)?.k,
        GainMethod::Lqrd => lqrd(sys, h, q, r)?.k,
    };
    let csg = (&k * &disc.g)[0];
    if csg == 0.0 || !csg.is_finite() {
        return Err(LqrError::SingularCsG(csg));
    }
    Ok(k)
}

/// Eigenvalues of the linear (equivalent-control) part of the DSMC loop.
///
/// With the Thiran surface s(k) = C_s x(k) − α C_s x(k−1) (3.10) and s(k+1) = 0, the
/// equivalent control is u_eq = −(C_s G)⁻¹ (C_s F − α C_s) x, so
/// x(k+1) = [F − G (C_s G)⁻¹ (C_s F − α C_s)] x. One eigenvalue is α (the C_s x
/// direction obeys C_s x(k+1) = α C_s x(k)); the other n − 1 are the sliding dynamics,
/// the invariant zeros of (F, G, C_s). α = 0 gives the conventional surface.
pub fn equivalent_control_eigs(
    f: &DMatrix<f64>,
    g: &DVector<f64>,
    cs: &RowDVector<f64>,
    alpha: f64,
) -> Result<Vec<Complex<f64>>, LqrError> {
    let n = f.nrows();
    shape("F", f, n, n)?;
    shape("G", &col(g), n, 1)?;
    let csm = DMatrix::from_row_slice(1, cs.len(), cs.as_slice());
    shape("Cs", &csm, 1, n)?;
    if !alpha.is_finite() {
        return Err(LqrError::Alpha(alpha));
    }
    let csg = (cs * g)[0];
    if csg == 0.0 {
        return Err(LqrError::SingularCsG(csg));
    }
    let row = (cs * f - cs * alpha) / csg;
    let m = f - g * row;
    // Schur iteration on non-finite data would not terminate.
    if !m.iter().all(|v| v.is_finite()) {
        return Err(LqrError::SingularCsG(csg));
    }
    sorted_eigs(&m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::discretize::c2d;
    use crate::control::model::Preset;

    #[test]
    fn scalar_riccati_closed_forms() {
        // Continuous: a = 1, b = 1, q = 1, r = 1 → s = 1 + √2.
        let one = DMatrix::from_element(1, 1, 1.0);
        let s = care(&one, &one, &one, &one).unwrap();
        assert!((s[(0, 0)] - (1.0 + 2f64.sqrt())).abs() < 1e-13);
        // Discrete: a = 2, b = 1, q = 1, r = 1 → s² − 4s − 1 = 0, s = 2 + √5.
        let two = DMatrix::from_element(1, 1, 2.0);
        let s = dare(&two, &one, &one, &one).unwrap();
        assert!((s[(0, 0)] - (2.0 + 5f64.sqrt())).abs() < 1e-12);
    }

    #[test]
    fn double_integrator_lqr_closed_form() {
        // A = [[0,1],[0,0]], B = [0,1], Q = I, R = 1 → K = [1, √3].
        let a = DMatrix::from_row_slice(2, 2, &[0.0, 1.0, 0.0, 0.0]);
        let b = DVector::from_column_slice(&[0.0, 1.0]);
        let sol = lqr(&a, &b, &q_diag(&[1.0, 1.0]), 1.0).unwrap();
        assert!((sol.k[0] - 1.0).abs() < 1e-12 && (sol.k[1] - 3f64.sqrt()).abs() < 1e-12);
        assert!(sol.eig.iter().all(|z| z.re < 0.0));
    }

    #[test]
    fn bad_inputs_are_errors() {
        let m = Preset::WuChen.state_space();
        let d = c2d(&m, 0.03).unwrap();
        let q = q_diag(&[1.0, 1.0]);
        assert!(matches!(
            dlqr(&d.f, &d.g, &q, 0.0),
            Err(LqrError::RNotPd(_))
        ));
        assert!(matches!(
            dlqr(&d.f, &d.g, &q, f64::NAN),
            Err(LqrError::RNotPd(_))
        ));
        assert!(matches!(
            dlqr(&d.f, &d.g, &q_diag(&[1.0, -1.0]), 1.0),
            Err(LqrError::QNotPsd)
        ));
        assert!(matches!(
            dlqr(&d.f, &d.g, &q_diag(&[1.0]), 1.0),
            Err(LqrError::Shape { .. })
        ));
        let nonsq = DMatrix::zeros(2, 3);
        assert!(matches!(
            dlqr(&nonsq, &d.g, &q, 1.0),
            Err(LqrError::Shape { .. })
        ));
        let mut fnan = d.f.clone();
        fnan[(0, 1)] = f64::NAN;
        assert!(matches!(
            dlqr(&fnan, &d.g, &q, 1.0),
            Err(LqrError::NonFinite("A"))
        ));
        // Unstabilisable: unstable mode not reachable.
        let a = DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 2.0]);
        let b = DVector::from_column_slice(&[1.0, 0.0]);
        assert!(matches!(lqr(&a, &b, &q, 1.0), Err(LqrError::NoSolution(_))));
        assert!(matches!(
            dlqr(&(a * 1.5), &b, &q, 1.0),
            Err(LqrError::NoSolution(_))
        ));
        assert!(matches!(
            sliding_gain(&m, -1.0, &q, 1.0, GainMethod::Dlqr),
            Err(LqrError::Discretize(DiscretizeError::Period(_)))
        ));
    }

    #[test]
    fn equivalent_control_has_alpha_eigenvalue() {
        let m = Preset::WuChen.state_space();
        let d = c2d(&m, 0.03).unwrap();
        let cs = dlqr(&d.f, &d.g, &q_diag(&[10.0, 10.0]), 1.0).unwrap().k;
        for alpha in [0.0, 0.3] {
            let e = equivalent_control_eigs(&d.f, &d.g, &cs, alpha).unwrap();
            assert!(
                e.iter()
                    .any(|z| (z.re - alpha).abs() < 1e-12 && z.im.abs() < 1e-12),
                "{e:?}"
            );
        }
        assert!(matches!(
            equivalent_control_eigs(&d.f, &d.g, &cs, f64::NAN),
            Err(LqrError::Alpha(_))
        ));
        let zero = RowDVector::zeros(2);
        assert!(matches!(
            equivalent_control_eigs(&d.f, &d.g, &zero, 0.0),
            Err(LqrError::SingularCsG(_))
        ));
    }
}
