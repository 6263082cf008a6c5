"""The vehicle model (3), the terminal design (App. A) and Lemma 1's bounds.

Every matrix here is the Kronecker product of a one-axis matrix with I_m, because
the double integrator is the same along each axis; the state is x = [q; p].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg

from groundstation.control.params import AdmmParams, FlockParams
from groundstation.control.types import FloatArray, frozen_array


@dataclass(frozen=True)
class DoubleIntegrator:
    """Euler-discretised double integrator (3) with step T_s in m dimensions.

    Attributes:
        dim: Spatial dimension m.
        sample_time_s: Step T_s in seconds.
    """

    dim: int
    sample_time_s: float

    @cached_property
    def a(self) -> FloatArray:
        """A = [[1, T_s], [0, 1]] ⊗ I_m, (2m, 2m)."""
        ts = self.sample_time_s
        return frozen_array(np.kron(np.array([[1.0, ts], [0.0, 1.0]]), np.eye(self.dim)))

    @cached_property
    def b(self) -> FloatArray:
        """B = [T_s²/2, T_s]ᵀ ⊗ I_m, (2m, m)."""
        ts = self.sample_time_s
        return frozen_array(np.kron(np.array([[ts * ts / 2.0], [ts]]), np.eye(self.dim)))

    @property
    def nx(self) -> int:
        """State size 2m."""
        return 2 * self.dim

    def step(self, x: FloatArray, u: FloatArray) -> FloatArray:
        """One step of (3) for states (…, 2m) and inputs (…, m)."""
        return x @ self.a.T + u @ self.b.T

    def prediction(self, horizon: int) -> tuple[FloatArray, FloatArray]:
        """Condensed prediction X = Φ x0 + Γ U over t = 1..H.

        Returns:
            (Φ, Γ) with Φ of shape (H·2m, 2m) and Γ of shape (H·2m, H·m); block row t-1
            of X is x(t), block column s of U is u(s).
        """
        nx, nu = self.nx, self.dim
        phi = np.zeros((horizon * nx, nx))
        gamma = np.zeros((horizon * nx, horizon * nu))
        power = np.eye(nx)
        powers = [power]
        for _ in range(horizon):
            power = self.a @ power
            powers.append(power)
        for t in range(1, horizon + 1):
            phi[(t - 1) * nx : t * nx] = powers[t]
            for s in range(t):
                gamma[(t - 1) * nx : t * nx, s * nu : (s + 1) * nu] = powers[t - 1 - s] @ self.b
        return frozen_array(phi), frozen_array(gamma)


@dataclass(frozen=True)
class TerminalDesign:
    """Terminal controller κ = K x + G x_r and terminal weight P (App. A).

    K is the LQR gain of (A, B, Q, R), so A + BK is Schur stable; G = -K gives
    B(K + G) x_r = 0 for every reference. P solves the Lyapunov equation
    (A+BK)ᵀ P (A+BK) - P = -(Q + 2KᵀRK + δI), so Ξ = -δI ≼ 0 (the paper's
    inequality printed as ≽ 0 must read ≼ 0; docs/paper-notes.md).

    Attributes:
        k: (m, 2m) feedback gain K.
        g: (m, 2m) reference gain G.
        p: (2m, 2m) terminal weight P.
        q: (2m, 2m) stage weight Q.
        r: (m, m) input weight R.
    """

    k: FloatArray
    g: FloatArray
    p: FloatArray
    q: FloatArray
    r: FloatArray

    def xi(self, model: DoubleIntegrator) -> FloatArray:
        """Ξ = Q + 2KᵀRK + (A+BK)ᵀP(A+BK) - P of (20)."""
        acl = model.a + model.b @ self.k
        return self.q + 2.0 * self.k.T @ self.r @ self.k + acl.T @ self.p @ acl - self.p


def stage_weights(flock: FlockParams) -> tuple[FloatArray, FloatArray]:
    """(Q, R) from the flock parameters: Q = diag(q_p I, q_v I), R = r I."""
    m = flock.dim
    q = np.kron(np.diag([flock.q_position, flock.q_velocity]), np.eye(m))
    r = flock.r_input * np.eye(m)
    return frozen_array(q), frozen_array(r)


def terminal_design(
    model: DoubleIntegrator, q: FloatArray, r: FloatArray, *, margin: float = 1e-6
) -> TerminalDesign:
    """Design κ and P as in Appendix A (see :class:`TerminalDesign`).

    Args:
        model: The discretised double integrator.
        q: (2m, 2m) positive semi-definite stage weight.
        r: (m, m) positive-definite input weight.
        margin: δ > 0 making Ξ = -δI strictly negative definite.
    """
    a, b = model.a, model.b
    x = scipy.linalg.solve_discrete_are(a, b, q, r)
    k = -np.linalg.solve(r + b.T @ x @ b, b.T @ x @ a)
    acl = a + b @ k
    # (21): P with Ξ ≼ 0 — discrete Lyapunov AclᵀPAcl - P + W = 0.
    w = q + 2.0 * k.T @ r @ k + margin * np.eye(model.nx)
    p = scipy.linalg.solve_discrete_lyapunov(acl.T, w)
    p = 0.5 * (p + p.T)
    return TerminalDesign(
        k=frozen_array(k),
        g=frozen_array(-k),
        p=frozen_array(p),
        q=frozen_array(q),
        r=frozen_array(r),
    )


@dataclass(frozen=True, slots=True)
class Lemma1Bounds:
    """Constraint adjustments of Lemma 1 for a residual bound ε.

    Attributes:
        eta1_mps2: Input tightening η1 of (13) at t = 1.
        eta2_mps2: Additional tightening η2 of (13) for t >= 2.
        alpha_m: Separation relaxation α of (14), position rows only
            (docs/paper-notes.md explains why the velocity rows are left out).
        alpha_full: α exactly as printed in (14)/(32), using the whole state matrix.
    """

    eta1_mps2: float
    eta2_mps2: float
    alpha_m: float
    alpha_full: float

    def input_bounds(self, max_accel_mps2: float, horizon: int) -> FloatArray:
        """(H,) bound on ||u(k+s|k)|| for s = 0..H-1 after (13)."""
        out = np.full(horizon, max_accel_mps2 - self.eta1_mps2 - self.eta2_mps2)
        out[0] = max_accel_mps2
        if horizon > 1:
            out[1] = max_accel_mps2 - self.eta1_mps2
        return out

    def feasible_for(self, max_accel_mps2: float) -> bool:
        """Whether the tightened input set (13) is non-empty with room to move."""
        return max_accel_mps2 - self.eta1_mps2 - self.eta2_mps2 > 0.0


def lemma1_bounds(model: DoubleIntegrator, epsilon: float) -> Lemma1Bounds:
    """η1, η2 and α of Lemma 1 (13)-(14), (29), (32) for the residual bound ε."""
    m = model.dim
    a, b = model.a, model.b
    ab_b = np.hstack([a @ b, b])  # [AB  B], (2m, 2m), invertible (Remark 3)
    inv = np.linalg.inv(ab_b)
    top = np.hstack([np.eye(m), np.zeros((m, m))])
    bottom = np.hstack([np.zeros((m, m)), np.eye(m)])
    eta1 = 2.0 * epsilon * np.linalg.norm(top @ inv @ a @ a, 2)
    eta2 = 2.0 * epsilon * np.linalg.norm(bottom @ inv @ a @ a, 2)
    transition = (np.eye(2 * m) - b @ top @ inv @ a) @ a  # (30)
    alpha_full = 2.0 * epsilon * np.linalg.norm(transition, 2)
    alpha_pos = 2.0 * epsilon * np.linalg.norm(transition[:m], 2)
    return Lemma1Bounds(float(eta1), float(eta2), float(alpha_pos), float(alpha_full))


def assumption2_holds(flock: FlockParams) -> bool:
    """Assumption 2: r_c > 2(H+1) T_s v̄ + r_n."""
    reach = 2.0 * (flock.horizon + 1) * flock.sample_time_s * flock.max_speed_mps
    return flock.r_comm_m > reach + flock.r_sep_m


def assumption2_message(flock: FlockParams) -> str:
    """Human-readable statement of Assumption 2 with the numbers filled in."""
    reach = 2.0 * (flock.horizon + 1) * flock.sample_time_s * flock.max_speed_mps
    return (
        f"Assumption 2 requires r_c > 2(H+1)T_s v̄ + r_n = {reach + flock.r_sep_m:.3g} m, "
        f"but r_c = {flock.r_comm_m:.3g} m: a new neighbour may come closer than r_n "
        "before the controllers see it"
    )


def admm_adjustments(flock: FlockParams, admm: AdmmParams) -> tuple[FloatArray, float]:
    """Per-step input bounds (H,) and the first-step separation relaxation α.

    With ``tightening="none"`` the bounds are ū at every step (the input tightening (13)
    is dropped); the relaxation α of (14) applies in both modes.
    """
    model = DoubleIntegrator(flock.dim, flock.sample_time_s)
    bounds = lemma1_bounds(model, admm.epsilon)
    if admm.tightening == "none":
        return frozen_array(np.full(flock.horizon, flock.max_accel_mps2)), bounds.alpha_m
    return frozen_array(bounds.input_bounds(flock.max_accel_mps2, flock.horizon)), bounds.alpha_m
