"""Olfati-Saber's Algorithm 3: its building blocks, its bounds and its closed loop."""

from __future__ import annotations

import ast
import inspect
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from groundstation.control import olfati_saber as osm
from groundstation.control.olfati_saber import (
    FlockingTerms,
    OlfatiSaberController,
    OlfatiSaberGains,
    action_phi,
    bump,
    flocking_terms,
    govern_speed,
    phi_alpha,
    phi_beta,
    project_on_spheres,
    saturate_norm,
    sigma_1,
    sigma_grad,
    sigma_norm,
)
from groundstation.control.params import FlockParams
from groundstation.control.types import FlockState, Obstacle, Reference
from groundstation.errors import ModelError

GAINS = OlfatiSaberGains()
PARAMS = FlockParams()
EPS = GAINS.epsilon
TOL = 1e-9


def _zeros(dim: int) -> np.ndarray:
    return np.zeros(dim)


def _terms(
    q: np.ndarray,
    p: np.ndarray,
    q_r: np.ndarray,
    p_r: np.ndarray,
    obstacles: Sequence[Obstacle] = (),
) -> FlockingTerms:
    """Algorithm 3 terms with the default gains and the paper's d = 5 m, r = 7 m."""
    dim = q.shape[1]
    return flocking_terms(
        q,
        p,
        q_r,
        p_r,
        np.array([o.position_m for o in obstacles]).reshape(-1, dim),
        np.array([o.velocity_mps for o in obstacles]).reshape(-1, dim),
        np.array([o.radius_m for o in obstacles]),
        PARAMS.r_sep_m,
        PARAMS.r_comm_m,
        GAINS,
    )


# --- building blocks -------------------------------------------------------------------


@settings(max_examples=50, deadline=None)
@given(
    z=st.lists(st.floats(-20.0, 20.0), min_size=2, max_size=3),
    epsilon=st.floats(0.01, 1.0),
)
def test_sigma_norm_gradient_matches_central_differences(z: list[float], epsilon: float) -> None:
    point = np.array(z)
    step = 1e-6
    numeric = np.array(
        [
            (sigma_norm(point + step * e, epsilon) - sigma_norm(point - step * e, epsilon)).item()
            / (2 * step)
            for e in np.eye(point.size)
        ]
    )
    np.testing.assert_allclose(sigma_grad(point, epsilon), numeric, atol=1e-6)


def test_sigma_norm_is_zero_at_zero_and_grows_like_the_norm() -> None:
    assert sigma_norm(np.zeros(2), EPS) == 0.0
    far = np.array([3e3, 4e3])  # ||z|| = 5000: ||z||_σ ≈ ||z|| / sqrt(ε) - 1/ε
    assert sigma_norm(far, EPS) == pytest.approx(5e3 / np.sqrt(EPS) - 1 / EPS, rel=1e-4)
    # OS (9): the gradient is z / (1 + ε ||z||_σ) too.
    z = np.array([1.5, -2.0])
    np.testing.assert_allclose(sigma_grad(z, EPS), z / (1 + EPS * sigma_norm(z, EPS)))


@pytest.mark.parametrize("h", [0.2, 0.5, 0.9])
def test_bump_values(h: float) -> None:
    values = bump(np.array([0.0, h, (1 + h) / 2, 1.0, 1.5, -0.1]), h)
    np.testing.assert_allclose(values, [1.0, 1.0, 0.5, 0.0, 0.0, 0.0], atol=1e-15)
    # Continuous at h and 1, non-increasing on [0, 1].
    grid = np.linspace(0.0, 1.0, 2001)
    assert np.all(np.diff(bump(grid, h)) <= 0.0)
    assert bump(np.array(h + 1e-9), h) == pytest.approx(1.0, abs=1e-8)
    assert bump(np.array(1.0 - 1e-9), h) == pytest.approx(0.0, abs=1e-8)


@pytest.mark.parametrize(("a", "b"), [(5.0, 5.0), (2.0, 8.0)])
def test_action_function_vanishes_only_at_the_lattice_distance(a: float, b: float) -> None:
    assert action_phi(np.array(0.0), a, b) == pytest.approx(0.0, abs=1e-12)
    d_alpha = sigma_norm(np.array([PARAMS.r_sep_m]), EPS).item()
    r_alpha = sigma_norm(np.array([PARAMS.r_comm_m]), EPS).item()
    z = np.linspace(0.0, 1.2 * r_alpha, 500)
    phi = phi_alpha(z, r_alpha, d_alpha, GAINS.h_alpha, a, b)
    assert np.all(phi[z < d_alpha] < 0.0)  # repulsive inside the lattice distance
    assert np.all(phi[(z > d_alpha) & (z < r_alpha)] > 0.0)  # attractive up to r
    assert np.all(phi[z >= r_alpha] == 0.0)
    assert np.all(phi > -b) and np.all(phi < a)  # φ ranges over (-b, a)


def test_phi_beta_is_repulsive_and_vanishes_at_d_beta() -> None:
    d_beta = sigma_norm(np.array([1.0]), EPS).item()
    z = np.linspace(0.0, 2 * d_beta, 400)
    phi = phi_beta(z, d_beta, GAINS.h_beta)
    assert np.all(phi[z < d_beta] < 0.0)
    assert np.all(phi[z >= d_beta] == 0.0)


def test_sigma_1_is_bounded_and_linear_near_zero() -> None:
    z = np.array([[1e-4, -2e-4], [300.0, 400.0]])
    out = sigma_1(z)
    np.testing.assert_allclose(out[0], z[0], rtol=1e-7)
    assert np.linalg.norm(out[1]) < 1.0
    assert np.linalg.norm(out[1]) == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("dim", [2, 3])
def test_beta_agent_lies_on_the_sphere_and_moves_with_its_projection(dim: int) -> None:
    rng = np.random.default_rng(3)
    q = rng.uniform(-10, 10, (4, dim))
    p = rng.uniform(-2, 2, (4, dim))
    centres = rng.uniform(-3, 3, (2, dim))
    centre_vel = rng.uniform(-1, 1, (2, dim))
    radii = np.array([2.0, 4.5])
    q_hat, p_hat = project_on_spheres(q, p, centres, centre_vel, radii)
    distance = np.linalg.norm(q_hat - centres[None], axis=-1)
    np.testing.assert_allclose(distance, np.broadcast_to(radii, distance.shape))
    # q̂ = μ q + (1 - μ) y with μ = R / ||q - y||.
    mu = radii[None, :, None] / np.linalg.norm(q[:, None] - centres[None], axis=-1, keepdims=True)
    np.testing.assert_allclose(q_hat, mu * q[:, None] + (1 - mu) * centres[None])
    # p̂ is the time derivative of q̂ (finite differences along the motion).
    dt = 1e-6
    q_plus, _ = project_on_spheres(q + dt * p, p, centres + dt * centre_vel, centre_vel, radii)
    q_minus, _ = project_on_spheres(q - dt * p, p, centres - dt * centre_vel, centre_vel, radii)
    np.testing.assert_allclose(p_hat, (q_plus - q_minus) / (2 * dt), atol=1e-6)
    # Static obstacle: p̂ = μ P p is tangent to the sphere.
    _, p_static = project_on_spheres(q, p, centres, np.zeros_like(centres), radii)
    normal = q_hat - centres[None]
    np.testing.assert_allclose(np.sum(p_static * normal, axis=-1), 0.0, atol=1e-9)


def _naive_terms(
    q: np.ndarray, p: np.ndarray, q_r: np.ndarray, p_r: np.ndarray, obstacle: Obstacle
) -> np.ndarray:
    """Algorithm 3 with explicit loops over pairs, written straight from the formulas."""
    g = GAINS
    d_a = sigma_norm(np.array([PARAMS.r_sep_m]), EPS).item()
    r_a = sigma_norm(np.array([PARAMS.r_comm_m]), EPS).item()
    d_prime = g.beta_distance_ratio * PARAMS.r_sep_m
    d_b = sigma_norm(np.array([d_prime]), EPS).item()
    u = np.zeros_like(q)
    for i in range(q.shape[0]):
        for j in range(q.shape[0]):
            if i == j or np.linalg.norm(q[j] - q[i]) >= PARAMS.r_comm_m:
                continue
            z = sigma_norm(q[j] - q[i], EPS).item()
            n_ij = (q[j] - q[i]) / np.sqrt(1 + EPS * np.sum((q[j] - q[i]) ** 2))
            u[i] += g.c1_alpha * phi_alpha(np.array(z), r_a, d_a, g.h_alpha, g.a, g.b) * n_ij
            u[i] += g.c2_alpha * bump(np.array(z / r_a), g.h_alpha) * (p[j] - p[i])
        y, radius = obstacle.position_m, obstacle.radius_m
        mu = radius / np.linalg.norm(q[i] - y)
        a_k = (q[i] - y) / np.linalg.norm(q[i] - y)
        q_hat = mu * q[i] + (1 - mu) * y
        p_hat = mu * (np.eye(q.shape[1]) - np.outer(a_k, a_k)) @ p[i]
        if np.linalg.norm(q_hat - q[i]) < g.beta_range_ratio * d_prime:
            z = sigma_norm(q_hat - q[i], EPS).item()
            n_hat = (q_hat - q[i]) / np.sqrt(1 + EPS * np.sum((q_hat - q[i]) ** 2))
            u[i] += g.c1_beta * phi_beta(np.array(z), d_b, g.h_beta) * n_hat
            u[i] += g.c2_beta * bump(np.array(z / d_b), g.h_beta) * (p_hat - p[i])
        e = q[i] - q_r
        u[i] += -g.c1_gamma * e / np.sqrt(1 + e @ e) - g.c2_gamma * (p[i] - p_r)
    return u


@pytest.mark.parametrize("dim", [2, 3])
def test_vectorised_terms_match_a_loop_over_pairs(dim: int) -> None:
    rng = np.random.default_rng(11)
    q = rng.uniform(-6, 6, (8, dim))
    obstacle = Obstacle(np.full(dim, 9.0), _zeros(dim), 5.0)
    # Put two vehicles inside the β-range of the obstacle (outside its sphere).
    for row, clearance in ((0, 0.3), (1, 1.5)):
        direction = rng.normal(size=dim)
        q[row] = obstacle.position_m + (5.0 + clearance) * direction / np.linalg.norm(direction)
    p = rng.uniform(-2, 2, (8, dim))
    q_r, p_r = rng.uniform(-2, 2, dim), rng.uniform(-1, 1, dim)
    terms = _terms(q, p, q_r, p_r, [obstacle])
    np.testing.assert_allclose(terms.total(), _naive_terms(q, p, q_r, p_r, obstacle), atol=1e-10)
    assert np.any(terms.beta_gradient != 0.0)


def test_alpha_terms_are_internal_forces() -> None:
    """φ_α n_ij is antisymmetric and a_ij symmetric, so the α-terms sum to zero."""
    rng = np.random.default_rng(5)
    q, p = rng.uniform(-8, 8, (12, 2)), rng.uniform(-1, 1, (12, 2))
    terms = _terms(q, p, _zeros(2), _zeros(2))
    np.testing.assert_allclose(terms.alpha_gradient.sum(axis=0), 0.0, atol=1e-12)
    np.testing.assert_allclose(terms.alpha_consensus.sum(axis=0), 0.0, atol=1e-12)


# --- the controller: single steps ------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_pair_at_lattice_distance_feels_only_the_navigational_term(dim: int) -> None:
    q = np.zeros((2, dim))
    q[1, 0] = PARAMS.r_sep_m
    q[:, 1] = 3.0
    q_r = np.zeros(dim)
    q_r[0] = 1e3  # reference far away, at rest
    params = FlockParams(dim=dim)
    out = OlfatiSaberController(params).step(
        FlockState(q, np.zeros((2, dim))), Reference(q_r, _zeros(dim)), []
    )
    offset = q - q_r
    expected = -GAINS.c1_gamma * offset / np.sqrt(1 + np.sum(offset**2, axis=1, keepdims=True))
    assert np.all(np.linalg.norm(expected, axis=1) <= params.max_accel_mps2)  # not saturated
    np.testing.assert_allclose(out.input_mps2, expected, atol=1e-12)
    terms = _terms(q, np.zeros((2, dim)), q_r, _zeros(dim))
    np.testing.assert_allclose(terms.alpha_gradient, 0.0, atol=1e-12)


@pytest.mark.parametrize(("distance", "sign"), [(3.5, -1.0), (6.0, 1.0)])
def test_pair_off_the_lattice_distance_is_pushed_back_to_it(distance: float, sign: float) -> None:
    q = np.array([[0.0, 0.0], [distance, 0.0]])
    terms = _terms(q, np.zeros((2, 2)), _zeros(2), _zeros(2))
    # Vehicle 0 moves towards vehicle 1 (sign +1, attraction) or away (-1, repulsion).
    assert sign * terms.alpha_gradient[0, 0] > 0.1
    assert terms.alpha_gradient[0, 1] == 0.0


def test_out_of_range_pair_does_not_interact() -> None:
    q = np.array([[0.0, 0.0], [PARAMS.r_comm_m + 0.01, 0.0]])
    p = np.array([[1.0, 0.0], [-1.0, 0.0]])
    terms = _terms(q, p, _zeros(2), _zeros(2))
    assert np.all(terms.alpha_gradient == 0.0) and np.all(terms.alpha_consensus == 0.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_vehicle_heading_into_an_obstacle_is_pushed_out(dim: int) -> None:
    centre = np.full(dim, 40.0)
    radial = np.zeros(dim)
    radial[0] = -1.0
    obstacle = Obstacle(centre, _zeros(dim), 5.0)
    d_prime = GAINS.beta_distance_ratio * PARAMS.r_sep_m
    for clearance in (0.05 * d_prime, 0.5 * d_prime, 0.95 * d_prime):
        q = (centre + (5.0 + clearance) * radial)[None]
        p = (-1.0 * radial)[None]  # moving straight at the obstacle at 1 m/s
        terms = _terms(q, p, q[0], p[0], [obstacle])
        beta = terms.beta_gradient[0] + terms.beta_consensus[0]
        assert beta @ radial > 0.0  # outwards
    # Beyond d' the obstacle is not felt.
    q = (centre + (5.0 + 1.01 * d_prime) * radial)[None]
    terms = _terms(q, np.zeros((1, dim)), q[0], _zeros(dim), [obstacle])
    assert np.all(terms.beta_gradient == 0.0) and np.all(terms.beta_consensus == 0.0)


def test_vehicle_inside_an_obstacle_is_pushed_out() -> None:
    centre = np.array([40.0, 40.0])
    q = np.array([[37.0, 40.0]])  # 3 m from the centre of a 5 m sphere
    p = np.array([[1.0, 0.0]])  # still moving inwards
    terms = _terms(q, p, q[0], p[0], [Obstacle(centre, _zeros(2), 5.0)])
    assert terms.beta_gradient[0, 0] < -1.0
    assert terms.beta_consensus[0, 0] < 0.0


def test_step_reports_single_shot_statistics() -> None:
    ctrl = OlfatiSaberController(PARAMS)
    q = _initial_positions(np.random.default_rng(0), 10, 2)
    out = ctrl.step(FlockState(q, np.zeros_like(q)), Reference(_zeros(2), np.ones(2)), [])
    assert ctrl.name == "olfati-saber"
    assert out.input_mps2.shape == (10, 2)
    assert not out.input_mps2.flags.writeable
    stats = out.stats
    assert (stats.iterations, stats.residual, stats.converged) == (1, 0.0, True)
    assert (stats.solver_ms, stats.fallbacks, stats.infeasible) == (0.0, 0, 0)
    assert stats.compute_ms > 0.0
    assert not np.any(out.fallback_mask) and out.fallback_mask.shape == (10,)
    ctrl.reset()
    again = ctrl.step(FlockState(q, np.zeros_like(q)), Reference(_zeros(2), np.ones(2)), [])
    np.testing.assert_array_equal(again.input_mps2, out.input_mps2)


def test_hundred_vehicles_in_one_vectorised_step() -> None:
    rng = np.random.default_rng(2)
    q = rng.uniform(-30, 30, (100, 3))
    p = saturate_norm(rng.normal(size=(100, 3)), 3.0)
    ctrl = OlfatiSaberController(FlockParams(dim=3))
    obstacles = [
        Obstacle(np.zeros(3), np.zeros(3), 5.0),
        Obstacle(np.full(3, 20.0), np.ones(3), 3.0),
    ]
    out = ctrl.step(FlockState(q, p), Reference(_zeros(3), np.ones(3)), obstacles)
    assert out.input_mps2.shape == (100, 3)
    assert np.all(np.isfinite(out.input_mps2))


# --- bounds ----------------------------------------------------------------------------

_coordinate = st.floats(-30.0, 30.0, allow_nan=False)


@st.composite
def _scenes(draw: st.DrawFn) -> tuple[int, np.ndarray, np.ndarray, Reference, list[Obstacle]]:
    dim = draw(st.sampled_from([2, 3]))
    n = draw(st.integers(1, 8))
    q = np.array(
        draw(st.lists(st.lists(_coordinate, min_size=dim, max_size=dim), min_size=n, max_size=n))
    )
    raw_v = np.array(
        draw(
            st.lists(st.lists(st.floats(-5, 5), min_size=dim, max_size=dim), min_size=n, max_size=n)
        )
    )
    speed_scale = draw(st.floats(0.0, 1.0))
    p = saturate_norm(raw_v, PARAMS.max_speed_mps) * speed_scale
    ref = Reference(
        np.array(draw(st.lists(_coordinate, min_size=dim, max_size=dim))),
        np.array(draw(st.lists(st.floats(-2, 2), min_size=dim, max_size=dim))),
    )
    obstacles = [
        Obstacle(
            np.array(draw(st.lists(_coordinate, min_size=dim, max_size=dim))),
            np.array(draw(st.lists(st.floats(-1, 1), min_size=dim, max_size=dim))),
            draw(st.floats(0.5, 8.0)),
        )
        for _ in range(draw(st.integers(0, 2)))
    ]
    return dim, q, p, ref, obstacles


@settings(max_examples=150, deadline=None)
@given(scene=_scenes())
def test_input_and_next_speed_stay_bounded(
    scene: tuple[int, np.ndarray, np.ndarray, Reference, list[Obstacle]],
) -> None:
    dim, q, p, ref, obstacles = scene
    params = FlockParams(dim=dim)
    out = OlfatiSaberController(params).step(FlockState(q, p), ref, obstacles)
    u = out.input_mps2
    assert np.all(np.isfinite(u))
    assert np.all(np.linalg.norm(u, axis=1) <= params.max_accel_mps2 + TOL)
    next_speed = np.linalg.norm(p + params.sample_time_s * u, axis=1)
    assert np.all(next_speed <= params.max_speed_mps + TOL)


@settings(max_examples=150, deadline=None)
@given(
    dim=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**32 - 1),
    speed=st.one_of(st.floats(0.0, 3.0), st.floats(3.0, 3.19)),
    wish=st.floats(0.0, 2.0),
)
def test_speed_governor_is_the_projection_on_the_admissible_inputs(
    dim: int, seed: int, speed: float, wish: float
) -> None:
    """The governed input is admissible and no admissible input is closer to the wish.

    Speeds up to v̄ + T_s ū (= 3.2 m/s) keep the admissible set non-empty; above v̄ the
    projection can lie on both spheres at once (the third case of the governor).
    """
    rng = np.random.default_rng(seed)
    ts, v_max, u_max = 0.1, 3.0, 2.0
    direction = rng.normal(size=(2, dim))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    p = speed * direction[:1]
    wished = wish * direction[1:]
    u = govern_speed(wished, p, ts, v_max, u_max)
    assert np.linalg.norm(u) <= u_max + TOL
    assert np.linalg.norm(p + ts * u) <= v_max + TOL
    # Variational inequality of the projection on a convex set C: <w - u*, x - u*> <= 0.
    candidates = rng.uniform(-u_max, u_max, (400, dim))
    candidates = candidates[np.linalg.norm(candidates, axis=1) <= u_max]
    candidates = candidates[np.linalg.norm(p + ts * candidates, axis=1) <= v_max]
    assert np.all((candidates - u) @ (wished - u)[0] <= 1e-7)


def test_speed_governor_cases() -> None:
    p = np.array([[1.0, 0.0], [2.99, 0.0], [3.1, 0.0], [5.0, 0.0]])
    wished = np.array([[0.0, 2.0], [2.0, 0.0], [0.0, 2.0], [0.0, 1.0]])
    u = govern_speed(wished, p, 0.1, 3.0, 2.0)
    np.testing.assert_allclose(u[0], wished[0])  # admissible: untouched
    np.testing.assert_allclose(p[1] + 0.1 * u[1], [3.0, 0.0])  # next speed scaled back to v̄
    # Above v̄ and turning: both bounds active, the input keeps its sideways sense.
    assert np.linalg.norm(u[2]) == pytest.approx(2.0)
    assert np.linalg.norm(p[2] + 0.1 * u[2]) == pytest.approx(3.0)
    assert u[2, 1] > 0.0 and u[2, 0] < 0.0
    np.testing.assert_allclose(u[3], [-2.0, 0.0])  # far above v̄: full brake


def test_saturation_keeps_direction() -> None:
    u = saturate_norm(np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]]), 2.0)
    np.testing.assert_allclose(u, [[1.2, 1.6], [0.3, 0.4], [0.0, 0.0]])


# --- malformed input -------------------------------------------------------------------


def test_malformed_input_raises_model_error() -> None:
    ctrl = OlfatiSaberController(PARAMS)
    q = np.zeros((2, 2))
    q[1, 0] = 6.0
    ref = Reference(_zeros(2), _zeros(2))
    with pytest.raises(ModelError):
        ctrl.step(FlockState(np.zeros((2, 3)), np.zeros((2, 3))), ref, [])
    with pytest.raises(ModelError):
        ctrl.step(FlockState(np.array([[np.nan, 0.0], [6.0, 0.0]]), np.zeros((2, 2))), ref, [])
    with pytest.raises(ModelError):
        ctrl.step(FlockState(q, np.array([[0.0, np.inf], [0.0, 0.0]])), ref, [])
    with pytest.raises(ModelError):
        ctrl.step(FlockState(q, np.zeros((2, 2))), Reference(np.zeros(3), np.zeros(3)), [])
    with pytest.raises(ModelError):
        ctrl.step(
            FlockState(q, np.zeros((2, 2))), Reference(np.array([0.0, np.nan]), _zeros(2)), []
        )
    with pytest.raises(ModelError):
        ctrl.step(FlockState(q, np.zeros((2, 2))), ref, [Obstacle(np.zeros(3), np.zeros(3), 1.0)])
    with pytest.raises(ModelError):
        ctrl.step(FlockState(q, np.zeros((2, 2))), ref, [Obstacle(np.ones(2), np.zeros(2), -1.0)])
    with pytest.raises(ModelError):
        ctrl.step(
            FlockState(q, np.zeros((2, 2))), ref, [Obstacle(np.ones(2), np.full(2, np.nan), 1.0)]
        )


@pytest.mark.parametrize(
    "change",
    [
        dict(a=6.0, b=5.0),
        dict(h_alpha=1.0),
        dict(epsilon=0.0),
        dict(c1_alpha=-1.0),
        dict(beta_range_ratio=1.0),
    ],
)
def test_impossible_gains_raise_model_error(change: dict[str, float]) -> None:
    with pytest.raises(ModelError):
        replace(GAINS, **change)


@pytest.mark.parametrize(
    "params",
    [
        FlockParams(r_comm_m=5.0),
        FlockParams(dim=4),
        FlockParams(max_accel_mps2=0.0),
        FlockParams(sample_time_s=-0.1),
    ],
)
def test_impossible_params_raise_model_error(params: FlockParams) -> None:
    with pytest.raises(ModelError):
        OlfatiSaberController(params)


def test_module_stays_in_the_numerics_layer() -> None:
    tree = ast.parse(inspect.getsource(osm))
    imported = {
        alias.name.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.Import)
        for alias in node.names
    } | {
        node.module.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.module
    }
    forbidden = {
        "threading",
        "socket",
        "asyncio",
        "textual",
        "pymavlink",
        "mcap",
        "multiprocessing",
    }
    assert not imported & forbidden


# --- closed loop: the DMPC paper's scenario --------------------------------------------


def _initial_positions(rng: np.random.Generator, n: int, dim: int) -> np.ndarray:
    """n points around the origin, pairwise at least r_n apart (bounded rejection sampling)."""
    points: list[np.ndarray] = []
    for _ in range(10_000):
        candidate = rng.uniform(-9.0, 9.0, dim)
        if all(np.linalg.norm(candidate - other) >= PARAMS.r_sep_m for other in points):
            points.append(candidate)
            if len(points) == n:
                break
    assert len(points) == n
    return np.array(points)


def _fly(dim: int, steps: int, seed: int) -> dict[str, float]:
    """Close the loop with the double integrator (3); return what the run reached."""
    params = FlockParams(dim=dim)
    ts = params.sample_time_s
    ctrl = OlfatiSaberController(params)
    q = _initial_positions(np.random.default_rng(seed), 10, dim)
    p = np.zeros_like(q)
    ref_q, ref_v = np.zeros(dim), np.zeros(dim)
    ref_v[:2] = 1.0
    centre = np.zeros(dim)
    centre[:2] = 40.0
    obstacles = [Obstacle(centre, np.zeros(dim), 5.0)]
    worst = {"obstacle": np.inf, "separation": np.inf, "speed": 0.0, "input": 0.0}
    for _ in range(steps):
        u = ctrl.step(FlockState(q, p), Reference(ref_q, ref_v), obstacles).input_mps2
        q, p = q + ts * p + 0.5 * ts**2 * u, p + ts * u  # (3)
        ref_q = ref_q + ts * ref_v
        gaps = np.linalg.norm(q[:, None] - q[None], axis=-1) + np.diag(np.full(10, np.inf))
        worst["obstacle"] = min(worst["obstacle"], np.linalg.norm(q - centre, axis=1).min())
        worst["separation"] = min(worst["separation"], gaps.min())
        worst["speed"] = max(worst["speed"], np.linalg.norm(p, axis=1).max())
        worst["input"] = max(worst["input"], np.linalg.norm(u, axis=1).max())
    worst["tracking"] = float(np.linalg.norm(q.mean(axis=0) - ref_q))
    return worst


@pytest.mark.parametrize("dim", [2, 3])
def test_flock_tracks_the_moving_reference(dim: int) -> None:
    run = _fly(dim, steps=300, seed=0)
    assert run["tracking"] < 5.0
    assert run["obstacle"] >= 5.0
    assert run["speed"] <= PARAMS.max_speed_mps + TOL
    assert run["input"] <= PARAMS.max_accel_mps2 + TOL
    # Olfati-Saber does not enforce r_n: the lattice is a soft equilibrium, and pairs
    # come closer than d while the flock gathers or goes round the obstacle.
    assert run["separation"] > 0.3 * PARAMS.r_sep_m


@pytest.mark.slow
@pytest.mark.parametrize(("dim", "seed"), [(2, 0), (2, 1), (3, 0)])
def test_flock_passes_the_obstacle_on_the_reference_path(dim: int, seed: int) -> None:
    """The reference runs straight through the obstacle; the flock goes round and rejoins.

    Going round costs Olfati-Saber's controller tens of metres of lag (the bounded
    navigational term pulls with at most c1γ); 150 s is enough to catch up again.
    """
    run = _fly(dim, steps=1500, seed=seed)
    d_prime = GAINS.beta_distance_ratio * PARAMS.r_sep_m
    assert 5.0 <= run["obstacle"] < 5.0 + 1.5 * d_prime  # the obstacle was met, not entered
    assert run["tracking"] < 5.0
    assert run["speed"] <= PARAMS.max_speed_mps + TOL
    assert run["input"] <= PARAMS.max_accel_mps2 + TOL
    assert run["separation"] > 0.3 * PARAMS.r_sep_m


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_baseline_keeps_its_lattice_at_r_n_on_the_paper_scenario(seed: int) -> None:
    """A fair baseline: the flock keeps the lattice distance d = r_n while it forms and
    after, instead of being squeezed by the navigational pull, and still tracks."""
    from groundstation.control.metrics import time_series
    from sim.runner import run_scenario
    from sim.scenario import load_builtin, with_overrides

    sc = with_overrides(load_builtin("paper"), seed=seed, steps=300)
    res = run_scenario(sc, OlfatiSaberController(sc.flock))
    r_n = sc.flock.r_sep_m
    separation = time_series(res.records, sc.flock)["min_separation_m"]
    assert separation.min() >= 0.75 * r_n  # the old gains squeezed it to 0.4 r_n
    nearest = []
    for rec in res.records[-50:]:
        q = rec.position_m
        gaps = np.linalg.norm(q[:, None] - q[None], axis=-1) + np.diag(np.full(len(q), np.inf))
        nearest.append(gaps.min(axis=1).mean())
    assert 0.95 * r_n <= float(np.mean(nearest)) <= 1.1 * r_n  # a lattice at d = r_n
    last = res.records[-1]
    lag = np.linalg.norm(last.position_m.mean(axis=0) - last.reference.position_m)
    assert lag < 1.0
