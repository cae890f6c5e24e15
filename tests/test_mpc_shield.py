"""Closed loop with exact predictions: the MPC-shielded agent never overlaps under FCL (issue 4).

One case costs about a second (15 steps of the multi-start NMPC), so the default run checks the property on
40 drawn cases and ``pytest -m slow`` on 500; ``dmps-verify shield-check`` measures both shields on 200."""

from __future__ import annotations

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from dmps_verify.shield_check import make_case, run_case

SEEDS = st.integers(0, 2**31 - 1)


def check_mpc_shield_never_overlaps(seed: int) -> None:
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


@settings(max_examples=40, deadline=None)
@given(SEEDS)
def test_mpc_shield_never_overlaps_with_exact_predictions(seed):
    check_mpc_shield_never_overlaps(seed)


@pytest.mark.slow
@settings(max_examples=500, deadline=None)
@given(SEEDS)
def test_mpc_shield_never_overlaps_on_500_cases(seed):
    check_mpc_shield_never_overlaps(seed)


def test_cases_are_deterministic_and_conflicting():
    a, b = make_case(5), make_case(5)
    assert a.ego == b.ego and a.others == b.others
    assert 1 <= len(a.others) <= 3


def test_shield_check_cli_reports_both_shields_with_and_without_the_swept_bound(tmp_path):
    import json

    from dmps_verify.cli import main

    for flag, bound in (([], True), (["--no-swept-bound"], False)):
        out = tmp_path / str(bound)
        assert main(["shield-check", "--cases", "2", *flag, "--out", str(out)]) == 0
        res = json.loads((out / "shield_check.json").read_text())
        assert res["cases"] == len(res["rows"]) == 2 and res["swept_bound"] is bound
        for key in ("mpc_overlap", "cbf_overlap", "mpc_swept_sampled_cases"):
            assert res[key]["of"] == 2


def test_shield_with_both_solvers_keeps_every_ipopt_feasible_start_and_never_overlaps(tmp_path):
    # Under ipopt+fatrop the shield tries IPOPT's starts first and Fatrop's after, so each case IPOPT could
    # start stays a case, and a case IPOPT could not start may join.
    import json

    from controllers.nmpc import SOLVERS
    from dmps_verify.cli import NMPC_SOLVERS, main

    assert NMPC_SOLVERS == SOLVERS
    for seed in range(12):
        case = make_case(seed)
        ref, both = run_case(case, "mpc"), run_case(case, "mpc", nmpc_solver="ipopt+fatrop")
        assert both["feasible_start"] or not ref["feasible_start"], seed
        if both["feasible_start"]:
            assert not both["overlap"] and both["swept_contacts_sampled"] == 0, (seed, both)
    assert main(["shield-check", "--cases", "2", "--nmpc-solver", "fatrop", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "shield_check.json").read_text())["nmpc_solver"] == "fatrop"
