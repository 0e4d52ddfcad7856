"""Translation direction from two views with a known rotation (the paper's eqs. 2–6, docs/design.md §3.2–3.3).

Convention (proved by tests on noiseless tracks): frame 1 is the earlier image, frame 2 the later one.
``R_c = C_c2^c1`` maps camera-2 vectors into camera-1 axes (eq. 4 multiplies the gyro increments on the right),
and ``T`` is the camera displacement from frame 1 to frame 2 expressed in camera-1 axes. A landmark seen at
normalized ``m1`` (frame 1) and ``m2`` (frame 2) then satisfies x1 = R_c x2 + T, so

    m1ᵀ [T×] R_c m2 = 0                                      (eq. 2, with m' = m1 and m = m2)

and with T = T_z [u_T, v_T, 1] each track gives one linear equation in (u_T, v_T) (eq. 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .rotation import dcm_to_rotvec, rotvec_to_dcm, skew
from .types import SolutionReason

Array = NDArray[np.float64]


def _cross(x: Array, y: Array) -> Array:
    """x × y row by row for (N, 3) arrays, or against one 3-vector (a 3×3 product then): np.cross spends most
    of its time on axis handling for these short rows."""
    if x.ndim == 1:
        return y @ skew(x).T  # x × y_i = [x×] y_i
    if y.ndim == 1:
        return x @ skew(y)  # x_i × y = −[y×] x_i
    x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
    y0, y1, y2 = y[:, 0], y[:, 1], y[:, 2]
    out = np.empty(x.shape)
    out[:, 0] = x1 * y2 - x2 * y1
    out[:, 1] = x2 * y0 - x0 * y2
    out[:, 2] = x0 * y1 - x1 * y0
    return out


def camera_rotation_from_gyro(dtheta_b_rad: Array, C_b_c: Array) -> Array:
    """R_c = C_c2^c1 from the bias-corrected body angle increments between the frames (eqs. 4–6).

    Eq. 5 truncates the exponential at second order; the exact exponential is used here.
    """
    R = np.eye(3)
    for dth in np.atleast_2d(dtheta_b_rad):
        R = R @ rotvec_to_dcm(C_b_c @ dth)  # eq. 4: R_{k+1} = R_k A_k, eq. 6: σ = C_b^c ω dt
    return R


@dataclass(frozen=True, slots=True)
class EpipolarSolution:
    """Result of :func:`solve_translation`."""

    ok: bool
    reason: SolutionReason  # "ok" or why not
    uv_T: Array  # (u_T, v_T)
    cov: Array  # 2×2 covariance of uv_T from the pixel noise
    inliers: NDArray[np.bool_]
    parallax: float  # median rotation-compensated flow of the inliers [normalized units]
    J_rot: Array  # 2×3: d(uv_T)/dδθ for R_c ← (I + [δθ×]) R_c
    cond: float


def _rows(m1: Array, b: Array) -> Array:
    """c_i = b_i × a_i with a_i = [m1_i, 1]; the residual of track i is c_i · [u, v, 1]."""
    a = np.column_stack([m1, np.ones(len(m1))])
    return _cross(b, a)


def _residual_var(m1: Array, b: Array, R_c: Array, t: Array, sigma: float) -> Array:
    """Variance of each residual r_i = a_i·(t×b_i) from σ on both image points (first-order propagation)."""
    a = np.column_stack([m1, np.ones(len(m1))])
    d_a = _cross(t, b)[:, :2]  # ∂r/∂a (a's third entry is fixed at 1)
    d_m2 = (_cross(a, t) @ R_c)[:, :2]  # ∂r/∂m2 = R_cᵀ (a × t)
    return sigma**2 * (np.sum(d_a**2, axis=1) + np.sum(d_m2**2, axis=1))


def _wls(C: Array, w: Array) -> tuple[Array, Array] | None:
    """Weighted least squares for (u_T, v_T) and its normal matrix; None when that matrix is singular or not
    finite (inliers that all agree on one line, weights at the edge of float range)."""
    A = C[:, :2]
    AtW = A.T * w
    N = AtW @ A
    if not np.all(np.isfinite(N)):
        return None
    try:
        uv = np.linalg.solve(N, -AtW @ C[:, 2])
    except np.linalg.LinAlgError:
        return None
    return (uv, N) if np.all(np.isfinite(uv)) else None


def solve_translation(
    m1: Array,
    m2: Array,
    R_c: Array,
    sigma_norm: float,
    rng: np.random.Generator,
    *,
    ransac_iters: int = 64,
    inlier_chi2: float = 9.0,
    min_inliers: int = 8,
    min_parallax: float = 1e-3,
    min_flow_sigmas: float = 5.0,
    max_cond: float = 1e8,
) -> EpipolarSolution:
    """(u_T, v_T) by RANSAC over 2-point minimal sets, then weighted least squares on the inliers (eq. 3).

    ``m1``/``m2`` are (N, 2) normalized coordinates of the same tracks in frames 1 and 2. Only tracks whose
    rotation-compensated flow exceeds ``min_flow_sigmas`` times its noise (σ√2) and ``min_parallax`` take part:
    where the flow is comparable to the noise the coefficients of eq. 3 are themselves noise (errors in
    variables), which biases the solution and makes its covariance overconfident. Refuses with a reason when
    there are too few tracks or inliers, too little parallax, or the normal equations are ill-conditioned.
    """
    n = len(m1)
    nan2 = np.full(2, np.nan)
    empty = np.zeros(n, dtype=bool)

    def fail(reason: SolutionReason, parallax: float = float("nan"), cond: float = float("nan")) -> EpipolarSolution:
        return EpipolarSolution(False, reason, nan2, np.full((2, 2), np.nan), empty, parallax, np.zeros((2, 3)), cond)

    if n < max(2, min_inliers):
        return fail("too_few_tracks")
    h2 = np.column_stack([m2, np.ones(n)])
    b = h2 @ R_c.T  # R_c m2 in camera-1 axes
    flow = np.linalg.norm(b[:, :2] / b[:, 2:3] - m1, axis=1)
    moving = flow > max(min_parallax, min_flow_sigmas * np.sqrt(2.0) * sigma_norm)
    if moving.sum() < max(2, min_inliers):  # RANSAC draws pairs: fewer than two moving tracks is no geometry
        return fail("low_parallax", float(np.median(flow)))
    # From here on only the tracks with significant parallax are considered.
    idx = np.flatnonzero(moving)
    m1, b, flow, n = m1[idx], b[idx], flow[idx], len(idx)
    C = _rows(m1, b)

    # RANSAC: each hypothesis from two tracks; score by the count of residuals inside the χ² gate.
    best_count, best_t = -1, None
    needed = ransac_iters
    it = 0
    while it < needed:
        it += 1
        i, j = rng.choice(n, 2, replace=False)
        A2 = C[[i, j], :2]
        det = A2[0, 0] * A2[1, 1] - A2[0, 1] * A2[1, 0]
        if abs(det) < 1e-15:
            continue
        uv = np.linalg.solve(A2, -C[[i, j], 2])
        t = np.array([uv[0], uv[1], 1.0])
        var = _residual_var(m1, b, R_c, t, sigma_norm)
        count = int(np.sum((C @ t) ** 2 < inlier_chi2 * var))
        if count > best_count:
            best_count, best_t = count, t
            # Adaptive stopping: enough 2-point samples to draw one all-inlier pair with 99.9% probability.
            w = count / n
            if w >= 1.0:
                break
            if w > 0.0:  # no inlier at all (σ or coordinates at the edge of float range): keep drawing
                needed = min(ransac_iters, max(8, math.ceil(math.log(1e-3) / math.log(1.0 - w * w))))
    if best_t is None:
        return fail("degenerate_geometry")

    t = best_t
    inl = np.zeros(n, dtype=bool)
    for _ in range(3):  # re-weighted LS, inliers re-selected with the refined direction
        var = _residual_var(m1, b, R_c, t, sigma_norm)
        inl = (C @ t) ** 2 < inlier_chi2 * var
        if inl.sum() < min_inliers:
            return fail("too_few_inliers", float(np.median(flow)))
        sol = _wls(C[inl], 1.0 / var[inl])
        if sol is None:
            return fail("ill_conditioned", float(np.median(flow[inl])))
        uv, N = sol
        t = np.array([uv[0], uv[1], 1.0])
    parallax = float(np.median(flow[inl]))
    ev = np.linalg.eigvalsh(N)
    cond = float(ev[-1] / max(ev[0], 1e-300))
    if not np.isfinite(cond) or cond > max_cond:
        return fail("ill_conditioned", parallax, cond)

    # The reweighted solution freezes each σ_i at the previous iterate, which converges to a point that is not
    # the minimum of Σ (r_i/σ_i)² and pulls (u_T, v_T) towards the optical axis when the motion is off-axis: the
    # minimum itself by Gauss–Newton with σ_i's dependence on (u_T, v_T) in the Jacobian, as refine_motion does.
    a = np.column_stack([m1, np.ones(n)])[inl]
    got = _sampson_minimum(a, b[inl], C[inl], t, R_c, sigma_norm)
    if got is None:
        return fail("ill_conditioned", parallax, cond)
    uv, J = got
    N = J[:, :2].T @ J[:, :2]
    try:
        cov = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        return fail("ill_conditioned", parallax, cond)
    # Sensitivity of the solution to a rotation error R_c ← (I + [δθ×]) R_c: −N⁻¹ J_uvᵀ ∂e/∂δθ.
    J_rot = -cov @ (J[:, :2].T @ J[:, 2:])
    inliers = np.zeros(len(moving), dtype=bool)
    inliers[idx[inl]] = True
    return EpipolarSolution(True, "ok", uv, cov, inliers, parallax, J_rot, cond)


@dataclass(frozen=True, slots=True)
class MotionSolution:
    """Result of :func:`refine_motion`: translation direction and a rotation correction, jointly."""

    ok: bool
    reason: SolutionReason
    uv_T: Array
    theta: Array  # rotation correction: R_c,true ≈ exp([θ×]) R_c,given
    cov: Array  # 5×5 covariance of [u_T, v_T, θ]
    cond: float


def refine_motion(
    m1: Array,
    m2: Array,
    R_c: Array,
    sigma_norm: float,
    start: EpipolarSolution,
    *,
    iterations: int = 12,
    max_cond: float = 1e10,
) -> MotionSolution:
    """Gauss–Newton on the epipolar residuals of the inliers over (u_T, v_T, θ), from the 2-DOF solution.

    Beyond the paper: eq. 3 takes R_c from the gyros as exact, so gyro noise between the frames moves the
    focus of expansion by the rotation error times depth/baseline. Estimating a small rotation correction as
    well (five parameters, the essential matrix's degrees of freedom) lets the filter weigh the gyro-derived
    rotation against the image evidence through the joint covariance.
    """
    inl = start.inliers
    a = np.column_stack([m1[inl], np.ones(int(inl.sum()))])
    h2 = np.column_stack([m2[inl], np.ones(int(inl.sum()))])

    def normalized(uv_: Array, R_: Array) -> tuple[Array, Array, Array, Array, Array]:
        """Residuals divided by their σ (Sampson errors), and the pieces of their Jacobian."""
        b_ = h2 @ R_.T
        t_ = np.array([uv_[0], uv_[1], 1.0])
        c_ = _cross(b_, a)
        s_ = np.sqrt(_residual_var(a[:, :2], b_, R_, t_, sigma_norm))
        return (c_ @ t_) / s_, c_, b_, t_, s_

    # Gauss–Newton on the Sampson errors e_i = r_i/σ_i, rotation as a left perturbation R ← exp([δθ×]) R. σ_i
    # depends on the parameters: freezing it per iteration (plain reweighting) converges to a point that
    # is not the minimum and pulls (u_T, v_T) towards the optical axis when the motion is off-axis.
    got = _gauss_newton(
        (start.uv_T.copy(), R_c.copy()),
        lambda x: normalized(*x),
        lambda x, r: _sampson_jacobian(a, r[2], r[1], r[3], r[0], r[4], x[1], sigma_norm),
        lambda x, d: (x[0] + d[:2], rotvec_to_dcm(d[2:]) @ x[1]),
        iterations,
    )
    if got is None:
        nan55 = np.full((5, 5), np.nan)
        return MotionSolution(False, "ill_conditioned", start.uv_T, np.zeros(3), nan55, math.inf)
    (uv, R), _, N = got
    N = np.eye(5) if N is None else N  # no iteration asked for
    theta = dcm_to_rotvec(R @ R_c.T)
    if not np.all(np.isfinite(N)):  # overflowing residuals (a coordinate of 1e28 got this far): NaN steps
        return MotionSolution(False, "ill_conditioned", uv, theta, np.full((5, 5), np.nan), math.inf)
    ev = np.linalg.eigvalsh(N)
    cond = float(ev[-1] / max(ev[0], 1e-300))
    if not np.isfinite(cond) or cond > max_cond or ev[0] <= 0:
        return MotionSolution(False, "ill_conditioned", uv, theta, np.full((5, 5), np.nan), cond)
    return MotionSolution(True, "ok", uv, theta, np.linalg.inv(N), cond)


_EX, _EY = np.eye(3)[0], np.eye(3)[1]


def _gauss_newton(x, residuals, jacobian, step_to, iterations: int):
    """Gauss–Newton from ``x`` on the residual vector ``residuals(x)[0]`` (``residuals`` returns it first, with
    whatever ``jacobian(x, r)`` needs after it), ``step_to(x, δ)`` applying a step, halving a step that would
    increase the cost. Returns (x, its residuals' tuple, the last normal matrix JᵀJ), or None when one is
    singular."""
    r = residuals(x)
    cost = float(r[0] @ r[0])
    N = None
    for _ in range(iterations):
        J = jacobian(x, r)
        N = J.T @ J
        try:
            step = -np.linalg.solve(N, J.T @ r[0])
        except np.linalg.LinAlgError:
            return None
        lam = 1.0
        while lam > 1e-3:  # step halving: never accept a step that increases the cost
            x_n = step_to(x, lam * step)
            r_n = residuals(x_n)
            cost_n = float(r_n[0] @ r_n[0])
            if cost_n <= cost:
                break
            lam *= 0.5
        else:
            break
        done = np.max(np.abs(lam * step)) < 1e-12 or cost - cost_n <= 1e-12 * cost
        x, r, cost = x_n, r_n, cost_n
        if done:
            break
    return x, r, N


def _sampson_minimum(
    a: Array, b: Array, c: Array, t: Array, R: Array, sigma_norm: float, iterations: int = 8
) -> tuple[Array, Array] | None:
    """(u_T, v_T) minimizing the Sampson cost Σ (r_i/σ_i)² over the given tracks with R fixed, by Gauss–Newton
    from ``t`` with step halving, and the Jacobian ∂e/∂(u_T, v_T, θ) there; None when it is not finite."""

    def errors(t_: Array) -> tuple[Array, Array]:
        s_ = np.sqrt(_residual_var(a[:, :2], b, R, t_, sigma_norm))
        return (c @ t_) / s_, s_

    got = _gauss_newton(
        t, errors, lambda t_, r: _sampson_jacobian(a, b, c, t_, r[0], r[1], R, sigma_norm)[:, :2],
        lambda t_, d: np.array([t_[0] + d[0], t_[1] + d[1], 1.0]), iterations,
    )  # fmt: skip
    if got is None:
        return None
    t, (e, s), _ = got
    J = _sampson_jacobian(a, b, c, t, e, s, R, sigma_norm)
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(t))):
        return None
    return t[:2].copy(), J


def _sampson_jacobian(a: Array, b: Array, c: Array, t: Array, e: Array, s: Array, R: Array, sigma_norm: float) -> Array:
    """∂e/∂(u_T, v_T, θ) (N×5) of the Sampson errors e_i = r_i/σ_i of :func:`refine_motion`, the rotation as a left
    perturbation R ← exp([δθ×]) R; ``a``, ``b``, ``c``, ``t``, ``s`` as there. Derivation: docs/derivations.md
    (refine_motion's Jacobian)."""
    J_r = np.column_stack([c[:, :2], _cross(b, _cross(a, t))])
    # ∂σ_i/∂p from σ² = σ_n²(|P d_a|² + |P d_m|²), d_a = t × b, d_m = Rᵀ(a × t), P the first two rows.
    w_a = _cross(t, b)
    w_a[:, 2] = 0.0
    w_m = _cross(a, t) @ R
    w_m[:, 2] = 0.0
    Rw_m = w_m @ R.T
    g = np.column_stack(
        [
            np.sum(w_a * _cross(_EX, b), axis=1) + np.sum(Rw_m * _cross(a, _EX), axis=1),
            np.sum(w_a * _cross(_EY, b), axis=1) + np.sum(Rw_m * _cross(a, _EY), axis=1),
            -_cross(_cross(w_a, t), b) + _cross(Rw_m, _cross(a, t)),
        ]
    )
    J_s = (sigma_norm**2) * g / s[:, None]
    return (J_r - e[:, None] * J_s) / s[:, None]
