"""Mates beyond r_c but within Assumption 2's reach, avoided as moving obstacles."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from groundstation.control.dmpc import DmpcController
from groundstation.control.model import assumption2_holds
from groundstation.control.params import AdmmParams
from groundstation.control.problem import uncoordinated_obstacles
from groundstation.control.types import FlockState, Reference
from sim.flock import step_flock
from sim.scenario import load_builtin

# The paper's experiment (Sec. VII): Assumption 2 asks r_c > 1.21 m, r_c is 0.35 m.
EXPERIMENT = load_builtin("experiment").flock


def test_the_mates_about_to_meet_but_not_neighbours_become_obstacles_at_r_n() -> None:
    position = np.array([[0.0, 0.0], [0.3, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 0.6]])
    velocity = np.array([[0.1, 0.0], [0.0, 0.0], [-0.3, 0.0], [0.0, 0.0], [0.1, 0.0]])
    neighbours = [(1,), (0,), (), (), ()]  # r_c = 0.35
    out = uncoordinated_obstacles(position, velocity, neighbours, EXPERIMENT)
    # Vehicle 0: 1 is a neighbour; 2 closes in at 0.4 m/s from 1.0 m (0.36 m apart after
    # the 1.6 s horizon... just out of r_c: not yet); 4 keeps its 0.6 m; 3 is beyond reach.
    assert out[0][0].shape[0] == 0
    # Vehicle 1 (at rest): 2 comes from 0.7 m at 0.3 m/s, inside r_c within the horizon.
    pos1, r1 = out[1]
    assert pos1.shape == (1, 15, 2)
    np.testing.assert_allclose(r1, [0.25])
    t = 0.1 * np.arange(1, 16)
    np.testing.assert_allclose(pos1[0, :, 0], 1.0 - 0.3 * t)  # (17): constant velocity
    # Vehicle 3 (at rest): 2 moves away from it at 0.3 m/s: nothing to avoid.
    assert out[3][0].shape[0] == 0


def _closest_approach(admm: AdmmParams, steps: int = 60) -> float:
    """Two vehicles head-on at v̄ from 1.1 m apart, the reference between them."""
    ctrl = DmpcController(EXPERIMENT, admm, 2)
    state = FlockState(np.array([[-0.55, 0.0], [0.55, 0.01]]), np.array([[0.3, 0.0], [-0.3, 0.0]]))
    reference = Reference(np.zeros(2), np.zeros(2))
    closest = np.inf
    for _ in range(steps):
        u = ctrl.step(state, reference, ()).input_mps2
        state = step_flock(state, u, EXPERIMENT.sample_time_s)
        q = state.position_m
        closest = min(closest, float(np.linalg.norm(q[0] - q[1])))
    return closest


def test_the_papers_experiment_parameters_let_mates_meet_unless_they_avoid_each_other() -> None:
    assert not assumption2_holds(EXPERIMENT)
    r_n = EXPERIMENT.r_sep_m
    # Seen only at r_c = 0.35 m while closing at 0.6 m/s with ū = 0.2: too late to stop
    # short of r_n (0.21 m here; 0.16 m in a flight of the experiment).
    paper = replace(AdmmParams(), safety_filter=False)
    assert _closest_approach(paper) < r_n - 0.02
    # Avoided from 1.21 m as constant-velocity obstacles, then coordinated at r_c.
    assert _closest_approach(replace(paper, avoid_uncoordinated=True)) >= r_n
    # The safety filter's range is Assumption 2's: their committed plans keep r_n.
    assert _closest_approach(AdmmParams()) >= r_n - 1e-6


def test_with_assumption_2_there_is_nothing_to_avoid() -> None:
    flock = replace(EXPERIMENT, r_comm_m=1.3)
    assert assumption2_holds(flock)
    position = np.array([[0.0, 0.0], [1.25, 0.0]])
    out = uncoordinated_obstacles(position, np.zeros((2, 2)), [(), ()], flock)
    assert all(pos.shape[0] == 0 for pos, _ in out)  # 1.25 m is beyond the 1.21 m reach
