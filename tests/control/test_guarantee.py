"""Lemma 1, Assumption 2 and the safety filter stated for a configuration."""

from __future__ import annotations

import dataclasses

import pytest

from groundstation.control.guarantee import guarantees
from groundstation.control.params import AdmmParams
from sim.scenario import load_builtin


def test_the_papers_numbers_break_lemma_1_and_assumption_2_and_the_filter_covers_both() -> None:
    paper = load_builtin("paper")
    g = guarantees(paper.flock, paper.admm)
    assert not g.lemma1_holds and g.eta1_mps2 > paper.flock.max_accel_mps2
    assert guarantees(paper.flock, dataclasses.replace(paper.admm, epsilon=0.1)).eta1_mps2 == (
        pytest.approx(20.2, abs=0.1)
    )
    assert not g.assumption2_holds and g.assumption2_range_m == pytest.approx(14.6)
    assert g.safety_filter and g.separation_by_construction
    assert g.safety_range_m == pytest.approx(14.0)
    lines = g.lines()
    assert all(len(line) <= 30 for line in lines)
    assert lines[0].startswith("Lemma 1 fails") and lines[1].startswith("Assump. 2 fails")


def test_the_sitl_missions_numbers_meet_assumption_2_and_without_the_filter_nothing_is_built() -> (
    None
):
    flock = dataclasses.replace(
        load_builtin("paper").flock, horizon=10, max_speed_mps=0.9, r_sep_m=1.5, r_comm_m=3.5
    )
    g = guarantees(flock, dataclasses.replace(AdmmParams(), safety_filter=False))
    assert g.assumption2_holds  # 3.5 > 2 · 11 · 0.1 · 0.9 + 1.5 = 3.48
    assert not g.separation_by_construction
    assert g.lines()[2] == "filter: off (paper alone)"
