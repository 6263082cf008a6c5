"""What holds for a flock's numbers: Lemma 1, Assumption 2 and the safety filter.

The paper's separation proof needs Lemma 1's tightened input set (13) to be non-empty
and Assumption 2 (r_c > 2(H+1)T_s v̄ + r_n); at its own numbers neither holds
(docs/paper-notes.md). The safety filter (:mod:`~groundstation.control.committed`)
keeps r_n between executed steps without either. :func:`guarantees` states all three
for a configuration, for the operator's dashboard, the logs and the command line.
"""

from __future__ import annotations

from dataclasses import dataclass

from groundstation.control.committed import safety_range_m
from groundstation.control.model import DoubleIntegrator, assumption2_holds, lemma1_bounds
from groundstation.control.params import AdmmParams, FlockParams


@dataclass(frozen=True, slots=True)
class Guarantees:
    """The separation guarantees of one flock configuration.

    Attributes:
        lemma1_holds: Lemma 1's tightened input set (13) leaves room (ū − η1 − η2 > 0).
        eta1_mps2: η1 of (13).
        eta2_mps2: η2 of (13).
        alpha_m: α of (14) (position rows; docs/paper-notes.md).
        assumption2_holds: r_c > 2(H+1)T_s v̄ + r_n.
        assumption2_range_m: 2(H+1)T_s v̄ + r_n.
        r_comm_m: r_c.
        safety_filter: Whether the safety filter runs.
        safety_range_m: The range over which commitments are exchanged.
        r_sep_m: r_n: what the filter keeps between executed steps.
    """

    lemma1_holds: bool
    eta1_mps2: float
    eta2_mps2: float
    alpha_m: float
    assumption2_holds: bool
    assumption2_range_m: float
    r_comm_m: float
    safety_filter: bool
    safety_range_m: float
    r_sep_m: float

    @property
    def separation_by_construction(self) -> bool:
        """Whether executed steps keep r_n whatever ADMM does (the filter is on)."""
        return self.safety_filter

    def lines(self) -> list[str]:
        """Short lines (<= 30 characters) for the dashboard."""
        lemma = "holds" if self.lemma1_holds else f"fails (η1 {self.eta1_mps2:.3g})"
        a2 = (
            "holds"
            if self.assumption2_holds
            else f"fails (r_c {self.r_comm_m:.3g}<{self.assumption2_range_m:.3g})"
        )
        built = (
            f"filter: r_n by constr. ({self.safety_range_m:.3g} m)"
            if self.safety_filter
            else "filter: off (paper alone)"
        )
        return [f"Lemma 1 {lemma}"[:30], f"Assump. 2 {a2}"[:30], built[:30]]


def guarantees(flock: FlockParams, admm: AdmmParams) -> Guarantees:
    """The guarantees of a flock configuration (see :class:`Guarantees`)."""
    bounds = lemma1_bounds(DoubleIntegrator(flock.dim, flock.sample_time_s), admm.epsilon)
    reach = 2.0 * (flock.horizon + 1) * flock.sample_time_s * flock.max_speed_mps + flock.r_sep_m
    return Guarantees(
        lemma1_holds=bounds.feasible_for(flock.max_accel_mps2),
        eta1_mps2=bounds.eta1_mps2,
        eta2_mps2=bounds.eta2_mps2,
        alpha_m=bounds.alpha_m,
        assumption2_holds=assumption2_holds(flock),
        assumption2_range_m=reach,
        r_comm_m=flock.r_comm_m,
        safety_filter=admm.safety_filter,
        safety_range_m=safety_range_m(flock),
        r_sep_m=flock.r_sep_m,
    )


__all__ = ["Guarantees", "guarantees"]
