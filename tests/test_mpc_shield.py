"""Closed loop with exact predictions: the MPC-shielded agent never overlaps under FCL (issue 4)."""

from __future__ import annotations

from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dmps_verify.shield_check import make_case, run_case


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_mpc_shield_never_overlaps_with_exact_predictions(seed):
    """Others on fixed, known constant-velocity lines; a feasible start (the whole-run NMPC has a
    solution); the shield keeps its last feasible plan when a solve fails. No FCL overlap at any
    step, and none between steps. (The CBF's rate on the same cases is measured by ``dmps-verify shield-check``.)"""
    case = make_case(seed)
    res = run_case(case, "mpc")
    assume(res["feasible_start"])
    assert not res["overlap"], (seed, res)
    # Between steps too, by rotation-aware dense sampling of each step's motion (FCL's CCD is
    # translation-only per sub-step; its extra hits on turning vehicles are reported, not asserted).
    assert res["swept_contacts_sampled"] == 0, (seed, res)


def test_cases_are_deterministic_and_conflicting():
    a, b = make_case(5), make_case(5)
    assert a.ego == b.ego and a.others == b.others
    assert 1 <= len(a.others) <= 3
