"""Olfati-Saber's flocking with obstacle avoidance ("Algorithm 3"), the paper's baseline [8].

Reference: R. Olfati-Saber, "Flocking for multi-agent dynamic systems: algorithms and
theory", IEEE Trans. Automatic Control 51(3), 2006. Equation numbers in comments refer
to that paper (``OS (8)``); where no number is given the code follows the text of its
Sec. VII (β-agents) and Algorithm 3.

Each vehicle is an α-agent. Its input is the sum of

* the α-term: gradient of the σ-norm pair potential (attractive beyond the lattice
  distance d, repulsive inside it) plus velocity consensus with the neighbours within r;
* the β-term: the same two parts against β-agents, the projections of the vehicle on
  every nearby obstacle sphere (purely repulsive potential);
* the γ-term: bounded navigational feedback to the common reference (the virtual
  leader), ``-c1γ σ_1(q - q_r) - c2γ (p - p_r)``.

Olfati-Saber's algorithm knows no input or speed bounds; this module adds them after
the fact, which is what the DMPC paper compares against: the input is scaled back onto
the ū-ball, then a speed governor picks the input closest to it for which the discrete
double integrator's next velocity ``p + T_s u`` stays inside the v̄-ball.

Mapping of the parameters (:class:`~groundstation.control.params.FlockParams`):

* lattice distance d = ``r_sep_m`` (r_n), interaction range r = ``r_comm_m`` (r_c);
* each obstacle is a sphere (a disc in 2-D) of radius ``Obstacle.radius_m`` — in this
  project that radius already is the required vehicle-centre/obstacle-centre distance r_o,
  so ``FlockParams.r_obs_m`` is not used here; the β-agent desired distance d' is a margin
  *outside* that sphere, ``d' = beta_distance_ratio * r_sep_m``, with β-range r' = 1.2 d'.

Everything is vectorised over vehicles, vehicle pairs and obstacles; it works in 2-D and
3-D. Arrays are world-frame (ENU), metres and seconds.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from groundstation.control.params import FlockParams
from groundstation.control.types import (
    ControlOutput,
    ControlStats,
    FloatArray,
    FlockState,
    Obstacle,
    Reference,
)
from groundstation.errors import ModelError

# Below this length (m or m/s²) a vector is treated as zero when normalising it.
_TINY = 1e-12


@dataclass(frozen=True, slots=True)
class OlfatiSaberGains:
    """Gains and shape parameters of Algorithm 3.

    The shape parameters (ε, a, b, h_α, h_β, r'/d') are Olfati-Saber's own choices. The
    gains were tuned by Monte Carlo on the DMPC paper's 2-D scenario (ten vehicles placed
    at random at least r_n apart around the origin, r_n = 5 m, r_c = 7 m, v̄ = 3 m/s,
    ū = 2 m/s², T_s = 0.1 s, reference from the origin at (1, 1) m/s, static obstacle of
    radius 5 m at (40, 40) m right on the reference path), and checked in 3-D:

    * ``c1_gamma = ū``: the bounded pull σ_1 saturates beyond about 1 m, so c1γ is the
      pull itself; less leaves vehicles stuck behind the obstacle for tens of seconds;
    * ``c2_gamma = 2.5``, a little below ``2 sqrt(c1_gamma)``, and a strong α-consensus
      ``c2_alpha = 9``: the flock keeps its lattice at d = r_n while it gathers. With the
      earlier c2γ = 0.7, c2α = 3 the vehicles rushed in at up to c1γ / c2γ ≈ 2.9 m/s
      faster than the reference and squeezed to 2 m while forming; over 30 random starts
      of 300 steps the smallest separation goes from 1.99 to 4.14 m, the mean e(k) from
      6.19 to 5.95 and that of the last 20 % from 5.57 to 5.62 (docs/paper-notes.md,
      "The Olfati-Saber baseline");
    * ``c1_alpha = 2``: stiffer or weaker lattices gave more close encounters or longer
      lags;
    * ``beta_distance_ratio = 0.4`` (d' = 2 m for r_n = 5 m): with Olfati-Saber's
      example 0.2 (d' = 1 m) vehicles pressed by the pull entered the obstacle by up to
      0.4 m, because the β-gradient vanishes at contact (the σ-norm gradient is ∝ the
      distance) and 1 m is the braking distance from 2 m/s at ū.

    Attributes:
        c1_alpha: Gain of the α-α gradient term (m/s² per unit of φ_α n_ij).
        c2_alpha: Gain of the α-α velocity consensus term, 1/s.
        c1_beta: Gain of the α-β (obstacle) gradient term (m/s² per unit of φ_β n̂_ik).
        c2_beta: Gain of the α-β velocity term, 1/s (damps motion towards an obstacle).
        c1_gamma: Gain of the bounded navigational position term, m/s² (its maximum).
        c2_gamma: Gain of the navigational velocity term, 1/s.
        epsilon: Parameter ε of the σ-norm (8), 1/m (dimensionless in the paper).
        a: Action-function parameter a of φ (16), 0 < a <= b.
        b: Action-function parameter b of φ (16).
        h_alpha: Bump-function plateau h of ρ_h for α-α interaction (10), in (0, 1).
        h_beta: Bump-function plateau h of ρ_h for α-β interaction (10), in (0, 1).
        beta_distance_ratio: d' / r_sep: desired clearance d' (m) from the surface of
            the obstacle sphere, as a fraction of the lattice distance.
        beta_range_ratio: r' / d': β-neighbourhood range as a multiple of d' (> 1).
    """

    c1_alpha: float = 2.0
    c2_alpha: float = 9.0
    c1_beta: float = 20.0
    c2_beta: float = 4.0
    c1_gamma: float = 2.0
    c2_gamma: float = 2.5
    epsilon: float = 0.1
    a: float = 5.0
    b: float = 5.0
    h_alpha: float = 0.2
    h_beta: float = 0.9
    beta_distance_ratio: float = 0.4
    beta_range_ratio: float = 1.2

    def __post_init__(self) -> None:
        values = {
            name: getattr(self, name)
            for name in (
                "c1_alpha",
                "c2_alpha",
                "c1_beta",
                "c2_beta",
                "c1_gamma",
                "c2_gamma",
                "epsilon",
                "a",
                "b",
                "h_alpha",
                "h_beta",
                "beta_distance_ratio",
                "beta_range_ratio",
            )
        }
        for name, value in values.items():
            if not np.isfinite(value) or value < 0.0:
                raise ModelError(f"OlfatiSaberGains.{name} must be finite and >= 0, got {value}")
        for name in ("epsilon", "a", "beta_distance_ratio"):
            if values[name] <= 0.0:
                raise ModelError(f"OlfatiSaberGains.{name} must be > 0, got {values[name]}")
        if self.a > self.b:
            # OS (16): with a > b, φ(0) != 0 and the lattice distance is not an equilibrium.
            raise ModelError(f"OlfatiSaberGains needs a <= b, got a={self.a}, b={self.b}")
        for name in ("h_alpha", "h_beta"):
            if not 0.0 < values[name] < 1.0:
                raise ModelError(f"OlfatiSaberGains.{name} must be in (0, 1), got {values[name]}")
        if self.beta_range_ratio <= 1.0:
            raise ModelError(
                f"OlfatiSaberGains.beta_range_ratio must be > 1, got {self.beta_range_ratio}"
            )


# ---------------------------------------------------------------------------------------
# Pure building blocks (scalars or arrays; vector functions act on the last axis)
# ---------------------------------------------------------------------------------------


def sigma_norm(z: FloatArray, epsilon: float) -> FloatArray:
    """σ-norm ``||z||_σ = (sqrt(1 + ε ||z||²) - 1) / ε`` over the last axis, OS (8).

    Unlike ``||z||`` it is differentiable at ``z = 0``.

    Args:
        z: (..., m) vectors, m.
        epsilon: ε > 0.

    Returns:
        (...) σ-norms (units of m²-ish for small z, m for large z).
    """
    sq = np.sum(z * z, axis=-1)
    return np.asarray((np.sqrt(1.0 + epsilon * sq) - 1.0) / epsilon, dtype=np.float64)


def sigma_grad(z: FloatArray, epsilon: float) -> FloatArray:
    """Gradient of the σ-norm, ``σ_ε(z) = z / sqrt(1 + ε ||z||²)``, OS (9).

    With ``z = q_j - q_i`` this is the pair direction ``n_ij`` of OS (23).

    Args:
        z: (..., m) vectors, m.
        epsilon: ε > 0.

    Returns:
        (..., m) gradients.
    """
    sq = np.sum(z * z, axis=-1, keepdims=True)
    return np.asarray(z / np.sqrt(1.0 + epsilon * sq), dtype=np.float64)


def bump(z: FloatArray, h: float) -> FloatArray:
    """Bump function ρ_h, OS (10): 1 on [0, h), a half cosine down to 0 on [h, 1], else 0.

    Args:
        z: Scalar arguments (any shape), dimensionless.
        h: Plateau end in (0, 1).

    Returns:
        ρ_h(z), same shape as ``z``.
    """
    z = np.asarray(z, dtype=np.float64)
    ramp = 0.5 * (1.0 + np.cos(np.pi * (z - h) / (1.0 - h)))
    out = np.where(z < h, 1.0, np.where(z <= 1.0, ramp, 0.0))
    return np.asarray(np.where(z < 0.0, 0.0, out), dtype=np.float64)


def sigma_1(z: FloatArray) -> FloatArray:
    """Vector ``σ_1(z) = z / sqrt(1 + ||z||²)`` over the last axis (norm below 1).

    Used by the bounded navigational feedback of Algorithm 3.

    Args:
        z: (..., m) vectors.

    Returns:
        (..., m) vectors of norm < 1.
    """
    sq = np.sum(z * z, axis=-1, keepdims=True)
    return np.asarray(z / np.sqrt(1.0 + sq), dtype=np.float64)


def _sigma_1_scalar(x: FloatArray) -> FloatArray:
    """Scalar ``σ_1(x) = x / sqrt(1 + x²)``, OS (16)."""
    return np.asarray(x / np.sqrt(1.0 + x * x), dtype=np.float64)


def action_phi(z: FloatArray, a: float, b: float) -> FloatArray:
    """Uneven sigmoid ``φ(z) = ((a + b) σ_1(z + c) + (a - b)) / 2``, OS (16).

    With ``c = |a - b| / sqrt(4ab)`` it satisfies φ(0) = 0 for 0 < a <= b; it ranges
    over (-b, a): the repulsion can be stronger than the attraction.

    Args:
        z: Scalar arguments, σ-norm units.
        a: Parameter a > 0.
        b: Parameter b >= a.

    Returns:
        φ(z), same shape as ``z``.
    """
    c = abs(a - b) / np.sqrt(4.0 * a * b)
    return np.asarray(0.5 * ((a + b) * _sigma_1_scalar(z + c) + (a - b)), dtype=np.float64)


def phi_alpha(
    z: FloatArray, r_alpha: float, d_alpha: float, h: float, a: float, b: float
) -> FloatArray:
    """α-α action function ``φ_α(z) = ρ_h(z / r_α) φ(z - d_α)``, OS (15).

    Args:
        z: σ-norms of pair offsets.
        r_alpha: σ-norm r_α = ||r||_σ of the interaction range.
        d_alpha: σ-norm d_α = ||d||_σ of the lattice distance.
        h: Bump plateau h_α.
        a: Parameter a of φ.
        b: Parameter b of φ.

    Returns:
        φ_α(z): negative (repulsive) below d_α, positive (attractive) up to r_α, 0 beyond.
    """
    return np.asarray(bump(z / r_alpha, h) * action_phi(z - d_alpha, a, b), dtype=np.float64)


def phi_beta(z: FloatArray, d_beta: float, h: float) -> FloatArray:
    """α-β action function ``φ_β(z) = ρ_h(z / d_β) (σ_1(z - d_β) - 1)`` (Sec. VII).

    Args:
        z: σ-norms of the offsets to the β-agents.
        d_beta: σ-norm d_β = ||d'||_σ of the desired obstacle clearance.
        h: Bump plateau h_β.

    Returns:
        φ_β(z) <= 0 (purely repulsive), 0 at and beyond d_β.
    """
    return np.asarray(bump(z / d_beta, h) * (_sigma_1_scalar(z - d_beta) - 1.0), dtype=np.float64)


def project_on_spheres(
    position_m: FloatArray,
    velocity_mps: FloatArray,
    centre_m: FloatArray,
    centre_velocity_mps: FloatArray,
    radius_m: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """β-agents: projections of every vehicle on every obstacle sphere (Sec. VII).

    For a sphere of radius R_k centred y_k, ``μ = R_k / ||q - y_k||``,
    ``a_k = (q - y_k) / ||q - y_k||``, ``P = I - a_k a_kᵀ`` and
    ``q̂ = μ q + (1 - μ) y_k``, ``p̂ = μ P p``. For a moving sphere the same formula
    is applied to the motion relative to it, ``p̂ = ẏ_k + μ P (p - ẏ_k)``, which is
    the exact time derivative of q̂. A vehicle exactly at a centre is projected along +x.

    Args:
        position_m: (n, m) vehicle positions q_i.
        velocity_mps: (n, m) vehicle velocities p_i.
        centre_m: (K, m) sphere centres y_k.
        centre_velocity_mps: (K, m) sphere centre velocities.
        radius_m: (K,) sphere radii R_k.

    Returns:
        (n, K, m) β-agent positions q̂_ik and (n, K, m) velocities p̂_ik.
    """
    offset = position_m[:, None, :] - centre_m[None, :, :]
    dist = np.linalg.norm(offset, axis=-1, keepdims=True)
    fallback = np.zeros(position_m.shape[1])
    fallback[0] = 1.0
    unit = np.where(dist > _TINY, offset / np.maximum(dist, _TINY), fallback)
    mu = radius_m[None, :, None] / np.maximum(dist, _TINY)
    rel_vel = velocity_mps[:, None, :] - centre_velocity_mps[None, :, :]
    tangential = rel_vel - unit * np.sum(unit * rel_vel, axis=-1, keepdims=True)  # P (p - ẏ)
    q_hat = centre_m[None, :, :] + radius_m[None, :, None] * unit  # = μ q + (1 - μ) y
    p_hat = centre_velocity_mps[None, :, :] + mu * tangential
    return np.asarray(q_hat, dtype=np.float64), np.asarray(p_hat, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class FlockingTerms:
    """The parts of the Algorithm 3 input, unsaturated, per vehicle (each (n, m), m/s²).

    Attributes:
        alpha_gradient: ``c1α Σ_j φ_α(||q_j - q_i||_σ) n_ij`` (OS (23), first sum).
        alpha_consensus: ``c2α Σ_j a_ij(q) (p_j - p_i)`` (OS (23), second sum).
        beta_gradient: ``c1β Σ_k φ_β(||q̂_ik - q_i||_σ) n̂_ik``.
        beta_consensus: ``c2β Σ_k b_ik(q) (p̂_ik - p_i)``.
        gamma: ``-c1γ σ_1(q_i - q_r) - c2γ (p_i - p_r)``.
    """

    alpha_gradient: FloatArray
    alpha_consensus: FloatArray
    beta_gradient: FloatArray
    beta_consensus: FloatArray
    gamma: FloatArray

    def total(self) -> FloatArray:
        """(n, m) sum of all terms: the raw Algorithm 3 input u_i."""
        return np.asarray(
            self.alpha_gradient
            + self.alpha_consensus
            + self.beta_gradient
            + self.beta_consensus
            + self.gamma,
            dtype=np.float64,
        )


def flocking_terms(
    position_m: FloatArray,
    velocity_mps: FloatArray,
    reference_position_m: FloatArray,
    reference_velocity_mps: FloatArray,
    obstacle_position_m: FloatArray,
    obstacle_velocity_mps: FloatArray,
    obstacle_radius_m: FloatArray,
    lattice_distance_m: float,
    interaction_range_m: float,
    gains: OlfatiSaberGains,
) -> FlockingTerms:
    """Unbounded Algorithm 3 input of every vehicle, split into its terms.

    A pure function of already validated arrays; no input or speed bound is applied.

    Args:
        position_m: (n, m) positions q_i.
        velocity_mps: (n, m) velocities p_i.
        reference_position_m: (m,) γ-agent position q_r.
        reference_velocity_mps: (m,) γ-agent velocity p_r.
        obstacle_position_m: (K, m) obstacle sphere centres (K may be 0).
        obstacle_velocity_mps: (K, m) obstacle velocities.
        obstacle_radius_m: (K,) obstacle sphere radii.
        lattice_distance_m: Desired inter-agent distance d, m.
        interaction_range_m: α-neighbourhood range r > d, m.
        gains: Gains and shape parameters.

    Returns:
        The five terms, each (n, m) in m/s².
    """
    eps = gains.epsilon
    n, dim = position_m.shape
    d_alpha = float(sigma_norm(np.array([lattice_distance_m]), eps))
    r_alpha = float(sigma_norm(np.array([interaction_range_m]), eps))

    # α-α: all ordered pairs at once; offset[i, j] = q_j - q_i.
    offset = position_m[None, :, :] - position_m[:, None, :]
    dist = np.linalg.norm(offset, axis=-1)
    neighbour = (dist < interaction_range_m) & ~np.eye(n, dtype=bool)  # OS (2)
    z = sigma_norm(offset, eps)
    phi = np.where(neighbour, phi_alpha(z, r_alpha, d_alpha, gains.h_alpha, gains.a, gains.b), 0.0)
    n_ij = sigma_grad(offset, eps)  # OS (23)
    alpha_gradient = gains.c1_alpha * np.einsum("ij,ijk->ik", phi, n_ij)
    adjacency = np.where(neighbour, bump(z / r_alpha, gains.h_alpha), 0.0)  # OS (11)
    rel_vel = velocity_mps[None, :, :] - velocity_mps[:, None, :]  # p_j - p_i
    alpha_consensus = gains.c2_alpha * np.einsum("ij,ijk->ik", adjacency, rel_vel)

    # α-β: one β-agent per vehicle and obstacle.
    beta_gradient = np.zeros((n, dim))
    beta_consensus = np.zeros((n, dim))
    if obstacle_position_m.shape[0] > 0:
        d_prime = gains.beta_distance_ratio * lattice_distance_m
        r_prime = gains.beta_range_ratio * d_prime
        d_beta = float(sigma_norm(np.array([d_prime]), eps))
        q_hat, p_hat = project_on_spheres(
            position_m, velocity_mps, obstacle_position_m, obstacle_velocity_mps, obstacle_radius_m
        )
        to_beta = q_hat - position_m[:, None, :]
        centre_dist = np.linalg.norm(position_m[:, None, :] - obstacle_position_m[None], axis=-1)
        inside = centre_dist < obstacle_radius_m[None, :]
        beta_neighbour = inside | (np.linalg.norm(to_beta, axis=-1) < r_prime)
        z_beta = sigma_norm(to_beta, eps)
        grad = gains.c1_beta * phi_beta(z_beta, d_beta, gains.h_beta)[..., None]
        grad = grad * sigma_grad(to_beta, eps)
        # Off-nominal: inside a sphere q̂ - q points outwards, so the formula would pull
        # the vehicle in. Push it straight out with the strongest outward β-gradient and
        # match the β-agent velocity fully instead.
        if np.any(inside):
            outward = q_hat - obstacle_position_m[None, :, :]
            outward = outward / np.linalg.norm(outward, axis=-1, keepdims=True)
            peak = gains.c1_beta * _peak_beta_push(d_prime, gains)
            grad = np.where(inside[..., None], peak * outward, grad)
        b_ik = np.where(inside, 1.0, bump(z_beta / d_beta, gains.h_beta))
        b_ik = np.where(beta_neighbour, b_ik, 0.0)
        beta_gradient = np.sum(np.where(beta_neighbour[..., None], grad, 0.0), axis=1)
        beta_consensus = gains.c2_beta * np.einsum(
            "ik,ikm->im", b_ik, p_hat - velocity_mps[:, None, :]
        )

    # γ: bounded navigational feedback to the virtual leader.
    gamma = -gains.c1_gamma * sigma_1(position_m - reference_position_m[None, :])
    gamma = gamma - gains.c2_gamma * (velocity_mps - reference_velocity_mps[None, :])

    return FlockingTerms(
        alpha_gradient=np.asarray(alpha_gradient, dtype=np.float64),
        alpha_consensus=np.asarray(alpha_consensus, dtype=np.float64),
        beta_gradient=np.asarray(beta_gradient, dtype=np.float64),
        beta_consensus=np.asarray(beta_consensus, dtype=np.float64),
        gamma=np.asarray(gamma, dtype=np.float64),
    )


def _peak_beta_push(d_prime_m: float, gains: OlfatiSaberGains) -> float:
    """Largest ``|φ_β(||s||_σ)| ||σ_ε(s)||`` over clearances s in (0, d'], for the inside case."""
    clearance = np.linspace(0.0, d_prime_m, 257)[1:, None]
    d_beta = float(sigma_norm(np.array([d_prime_m]), gains.epsilon))
    push = -phi_beta(sigma_norm(clearance, gains.epsilon), d_beta, gains.h_beta)
    push = push * np.linalg.norm(sigma_grad(clearance, gains.epsilon), axis=-1)
    return float(np.max(push))


def saturate_norm(vectors: FloatArray, limit: float) -> FloatArray:
    """Scale every row whose 2-norm exceeds ``limit`` back onto the ball, keeping direction.

    Args:
        vectors: (n, m) vectors, e.g. inputs in m/s².
        limit: Bound on the 2-norm, same unit, >= 0.

    Returns:
        (n, m) vectors of norm <= ``limit``.
    """
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    scale = np.minimum(1.0, limit / np.maximum(norm, _TINY))
    return np.asarray(vectors * scale, dtype=np.float64)


def govern_speed(
    input_mps2: FloatArray,
    velocity_mps: FloatArray,
    sample_time_s: float,
    max_speed_mps: float,
    max_accel_mps2: float,
) -> FloatArray:
    """Closest input to ``input_mps2`` that keeps both the input and the next speed bounded.

    The discrete double integrator (3) gives ``p(k+1) = p + T_s u``, so the admissible
    inputs are the intersection of two balls, ``B_u = {||u|| <= ū}`` and
    ``B_v = {||u + p / T_s|| <= v̄ / T_s}``. The desired input is first scaled onto
    ``B_u`` (:func:`saturate_norm`, a no-op for the controller, which has done so
    already); per vehicle this then returns its Euclidean projection onto ``B_u ∩ B_v``:

    1. if the input is in ``B_v`` it is kept;
    2. else its radial projection on ``B_v`` (the next velocity scaled back onto the
       v̄-sphere) is used if it lies in ``B_u``;
    3. else the projection lies on both spheres: the point of their intersection circle
       nearest the input. (Only possible when the current speed already exceeds v̄: if
       ``0 ∈ B_v`` the projection onto ``B_v`` does not lengthen the input.)

    If the balls do not meet (the current speed exceeds v̄ by more than ``T_s ū``, which
    the governor itself never causes), the vehicle brakes at ū against its velocity.

    Args:
        input_mps2: (n, m) desired inputs, m/s².
        velocity_mps: (n, m) current velocities p, m/s.
        sample_time_s: T_s, s.
        max_speed_mps: v̄, m/s.
        max_accel_mps2: ū, m/s².

    Returns:
        (n, m) inputs with ``||u|| <= ū`` and ``||p + T_s u|| <= v̄`` (up to rounding)
        whenever that set is not empty.
    """
    u = saturate_norm(np.asarray(input_mps2, dtype=np.float64), max_accel_mps2)
    n, dim = u.shape
    ts = sample_time_s
    r_u = max_accel_mps2
    r_v = max_speed_mps / ts
    centre = -velocity_mps / ts  # centre of B_v
    c = np.linalg.norm(centre, axis=-1)
    axis = np.where((c > _TINY)[:, None], centre / np.maximum(c, _TINY)[:, None], _unit_x(n, dim))

    # 1. Already admissible.
    off = u - centre
    off_norm = np.linalg.norm(off, axis=-1)
    in_v = off_norm <= r_v
    # 2. Radial projection onto B_v.
    radial = centre + off * (r_v / np.maximum(off_norm, _TINY))[:, None]
    radial_ok = np.linalg.norm(radial, axis=-1) <= r_u
    # 3. Nearest point of the circle S_u ∩ S_v: axial coordinate t along ``axis`` from 0,
    #    radius rho, in the plane spanned by the axis and the input.
    t = (c * c + r_u * r_u - r_v * r_v) / (2.0 * np.maximum(c, _TINY))
    rho = np.sqrt(np.maximum(r_u * r_u - t * t, 0.0))
    perp = u - axis * np.sum(u * axis, axis=-1, keepdims=True)
    perp_norm = np.linalg.norm(perp, axis=-1, keepdims=True)
    perp_unit = np.where(
        perp_norm > _TINY, perp / np.maximum(perp_norm, _TINY), _any_perpendicular(axis)
    )
    circle = t[:, None] * axis + rho[:, None] * perp_unit
    # Balls disjoint: brake as hard as allowed (minimises the next speed).
    disjoint = c > r_u + r_v
    brake = r_u * axis

    out = np.where(
        in_v[:, None],
        u,
        np.where(radial_ok[:, None], radial, np.where(disjoint[:, None], brake, circle)),
    )
    return np.asarray(out, dtype=np.float64)


def _unit_x(n: int, dim: int) -> FloatArray:
    """(n, dim) rows equal to the first unit vector."""
    out = np.zeros((n, dim))
    out[:, 0] = 1.0
    return out


def _any_perpendicular(axis: FloatArray) -> FloatArray:
    """(n, m) unit vectors perpendicular to the unit rows of ``axis`` (m = 2 or 3)."""
    if axis.shape[1] == 2:
        return np.stack([-axis[:, 1], axis[:, 0]], axis=1)
    # Cross with the coordinate axis least aligned with ``axis``.
    helper = np.zeros_like(axis)
    helper[np.arange(axis.shape[0]), np.argmin(np.abs(axis), axis=1)] = 1.0
    cross = np.cross(axis, helper)
    return np.asarray(cross / np.linalg.norm(cross, axis=1, keepdims=True), dtype=np.float64)


# ---------------------------------------------------------------------------------------
# The controller
# ---------------------------------------------------------------------------------------


class OlfatiSaberController:
    """Olfati-Saber's Algorithm 3 with ū saturation and a v̄ speed governor.

    Stateless between steps (``reset`` is a no-op kept for the protocol).

    Args:
        params: Flock model, limits and radii; uses ``dim``, ``sample_time_s``,
            ``max_speed_mps``, ``max_accel_mps2``, ``r_sep_m`` (d) and ``r_comm_m`` (r).
        gains: Gains and shape parameters of the algorithm.

    Raises:
        ModelError: If the parameters are impossible (r_c <= r_n, non-positive limits...).
    """

    name = "olfati-saber"

    def __init__(self, params: FlockParams, gains: OlfatiSaberGains = OlfatiSaberGains()) -> None:
        if params.dim not in (2, 3):
            raise ModelError(f"dim must be 2 or 3, got {params.dim}")
        for key in ("sample_time_s", "max_speed_mps", "max_accel_mps2", "r_sep_m"):
            value = getattr(params, key)
            if not np.isfinite(value) or value <= 0.0:
                raise ModelError(f"FlockParams.{key} must be finite and > 0, got {value}")
        if not np.isfinite(params.r_comm_m) or params.r_comm_m <= params.r_sep_m:
            raise ModelError(
                f"FlockParams.r_comm_m ({params.r_comm_m}) must exceed r_sep_m ({params.r_sep_m})"
            )
        self.params = params
        self.gains = gains

    def reset(self) -> None:
        """Nothing to forget: the controller keeps no state between steps."""

    def step(
        self, state: FlockState, reference: Reference, obstacles: Sequence[Obstacle]
    ) -> ControlOutput:
        """Bounded Algorithm 3 inputs for every vehicle.

        Args:
            state: Measured positions (m) and velocities (m/s) at k, world frame, (n, dim).
            reference: Common reference (γ-agent) x_r(k), (dim,) each.
            obstacles: Obstacle spheres (centre, velocity, radius r_o in m) known at k.

        Returns:
            Inputs (n, dim) in m/s² with ``||u_i|| <= ū`` and ``||p_i + T_s u_i|| <= v̄``
            whenever the current speed allows it; statistics of a single-shot step.

        Raises:
            ModelError: On shape mismatches or non-finite values.
        """
        start = time.perf_counter()
        p = self.params
        obs_q, obs_v, obs_r = self._validate(state, reference, obstacles)
        terms = flocking_terms(
            state.position_m,
            state.velocity_mps,
            reference.position_m,
            reference.velocity_mps,
            obs_q,
            obs_v,
            obs_r,
            p.r_sep_m,
            p.r_comm_m,
            self.gains,
        )
        u = saturate_norm(terms.total(), p.max_accel_mps2)
        u = govern_speed(u, state.velocity_mps, p.sample_time_s, p.max_speed_mps, p.max_accel_mps2)
        stats = ControlStats(
            iterations=1,
            residual=0.0,
            converged=True,
            compute_ms=(time.perf_counter() - start) * 1e3,
            solver_ms=0.0,
            fallbacks=0,
            infeasible=0,
        )
        return ControlOutput(input_mps2=u, stats=stats)

    def _validate(
        self, state: FlockState, reference: Reference, obstacles: Sequence[Obstacle]
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Check shapes and finiteness; return stacked obstacle centres, velocities, radii."""
        dim = self.params.dim
        if state.position_m.ndim != 2 or state.position_m.shape[1] != dim:
            raise ModelError(f"state must be (n, {dim}), got {state.position_m.shape}")
        if state.velocity_mps.shape != state.position_m.shape:
            raise ModelError("state position and velocity shapes differ")
        if not (np.all(np.isfinite(state.position_m)) and np.all(np.isfinite(state.velocity_mps))):
            raise ModelError("state contains NaN or infinite values")
        for label, vec in (
            ("reference.position_m", reference.position_m),
            ("reference.velocity_mps", reference.velocity_mps),
        ):
            if vec.shape != (dim,):
                raise ModelError(f"{label} must be ({dim},), got {vec.shape}")
            if not np.all(np.isfinite(vec)):
                raise ModelError(f"{label} contains NaN or infinite values")
        centres = np.zeros((len(obstacles), dim))
        velocities = np.zeros((len(obstacles), dim))
        radii = np.zeros(len(obstacles))
        for k, obstacle in enumerate(obstacles):
            if obstacle.position_m.shape != (dim,) or obstacle.velocity_mps.shape != (dim,):
                raise ModelError(f"obstacle {k}: position and velocity must be ({dim},)")
            if not (
                np.all(np.isfinite(obstacle.position_m))
                and np.all(np.isfinite(obstacle.velocity_mps))
            ):
                raise ModelError(f"obstacle {k} contains NaN or infinite values")
            if not np.isfinite(obstacle.radius_m) or obstacle.radius_m <= 0.0:
                raise ModelError(f"obstacle {k}: radius_m must be finite and > 0")
            centres[k] = obstacle.position_m
            velocities[k] = obstacle.velocity_mps
            radii[k] = obstacle.radius_m
        return centres, velocities, radii
