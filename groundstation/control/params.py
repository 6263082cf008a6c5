"""Typed, frozen parameters of the flock controller and its model.

Plain values only: loading them from TOML lives in :mod:`sim.scenario` (and, later,
the mission loader), so the numerics never see a file.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

Tightening = Literal["none", "lemma1"]
SeparationMode = Literal["coupled", "split", "coupled+own"]
SEPARATION_MODES: tuple[SeparationMode, ...] = ("coupled", "split", "coupled+own")
StopRule = Literal["local", "global"]
STOP_RULES: tuple[StopRule, ...] = ("local", "global")


@dataclass(frozen=True, slots=True)
class FlockParams:
    """Model, limits and radii shared by every vehicle of a flock (paper Sec. II, VI).

    Attributes:
        dim: Spatial dimension m (2 or 3).
        sample_time_s: Control period T_s in seconds.
        horizon: Prediction horizon H in steps (>= 2).
        max_speed_mps: Speed bound v̄ (the paper's p̄) in m/s, 2-norm (2).
        max_accel_mps2: Input bound ū in m/s², 2-norm (2).
        r_sep_m: Minimum separation between flock mates r_n in m (6).
        r_comm_m: Proximity-network radius r_c in m (4); must exceed r_sep_m.
        r_obs_m: Minimum vehicle-obstacle distance r_o in m (16).
        q_position: Weight of position error in Q (Q = diag(q_p I, q_v I)).
        q_velocity: Weight of velocity error in Q.
        r_input: Weight of the input in R (R = r I).
        polygon_sides: Sides of the inscribed polygon approximating 2-norm bounds in 2-D
            (in 3-D the polyhedron uses this many azimuths on each of its latitude rings).
    """

    dim: int = 2
    sample_time_s: float = 0.1
    horizon: int = 15
    max_speed_mps: float = 3.0
    max_accel_mps2: float = 2.0
    r_sep_m: float = 5.0
    r_comm_m: float = 7.0
    r_obs_m: float = 5.0
    q_position: float = 1.0
    q_velocity: float = 1.0
    r_input: float = 0.1
    polygon_sides: int = 8


@dataclass(frozen=True, slots=True)
class AdmmParams:
    """Consensus-ADMM settings (22)-(24) and the stop criterion (12).

    Attributes:
        rho: Penalty weight ρ_i of the augmented cost (10), same for every vehicle.
        max_iterations: Iteration cap of one control step (paper: 10).
        epsilon: Residual bound ε of (12), in state units (m and m/s).
        tightening: ``"lemma1"`` applies Lemma 1's input tightening (13); ``"none"``
            runs the untightened controller. The relaxation α of (14) applies in both.
        warm_start_multipliers: Start each step from the shifted multipliers λ of the
            previous step instead of λ = 0 (Algorithm 1, line 4); see docs/paper-notes.md.
        separation: How P_i writes the linearised separation (6) of i and a neighbour
            j: ``"coupled"`` the paper's ηᵀ(q_i - q_j) >= r_n on i and its copy of j;
            ``"split"`` the half-space split at the plans' midpoint, i and the copy of j
            each on its half; ``"coupled+own"`` the coupled row plus i's own half. The
            halves keep executed steps apart when ADMM stops before consensus
            (docs/paper-notes.md).
        margin_m: Planning buffer: the local problems ask for r_n + margin between
            flock mates (the checks still use r_n - α).
        stop: Where the stop criterion (12) is checked. ``"local"``: vehicle i stops
            iterating once its own residual and those of all its neighbours are <= ε
            (its neighbours then take its last messages as final); ``"global"``: every
            vehicle stops once all residuals of the flock are <= ε. Both stop at the
            iteration cap (docs/paper-notes.md).
        avoid_uncoordinated: Flock mates outside N_i(k) but within the reach of
            Assumption 2 (2(H+1)T_s v̄ + r_n), whose constant-velocity course comes
            within r_c of i's in the horizon, enter P_i as obstacles (16) at r_n, moving
            at their measured velocity (17). Where Assumption 2 holds there are none;
            where it does not (the paper's own parameters), a mate can otherwise close
            in unseen until it is too late to stop (docs/paper-notes.md).
        safety_filter: Pass every vehicle's ADMM plan through its safety filter
            (:mod:`~groundstation.control.committed`): each commits to a plan ending at rest
            that keeps its half of every pair within the safety range 2 H T_s v̄ + r_n, so
            flock mates stay r_n apart at every executed step whatever ADMM's residual.
            False: the paper's controller alone.
    """

    rho: float = 70.0
    max_iterations: int = 10
    epsilon: float = 0.5
    tightening: Tightening = "none"
    warm_start_multipliers: bool = True
    separation: SeparationMode = "coupled"
    margin_m: float = 0.0
    stop: StopRule = "global"
    avoid_uncoordinated: bool = False
    safety_filter: bool = True
