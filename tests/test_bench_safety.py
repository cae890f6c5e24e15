"""`dmps-verify bench safety --json` prints one parseable object with every layer's percentiles."""

from __future__ import annotations

import json

from dmps_verify.cli import main

KEYS = (
    "dmps",
    "cbf_osqp",
    "cbf_cvxpy",
    "nmpc_h10_cold",
    "nmpc_h10_warm",
    "nmpc_h10_no_swept_bound_warm",
    "nmpc_h30_warm",
    "nmpc_multistart",
)


def test_bench_safety_json(capfd):
    args = ["bench", "safety", "--json", "--scenes", "1", "--steps", "2", "--nmpc-agents", "2"]
    rc = main([*args, "--nmpc-solver", "ipopt,fatrop"])
    assert rc == 0
    out = capfd.readouterr().out  # native libraries' prints must not reach stdout
    res = json.loads(out)
    for key in KEYS:
        rec = res[key]
        assert rec["n"] >= 1
        assert 0 < rec["p50_ms"] <= rec["p90_ms"] <= rec["p99_ms"]
    # every NMPC key also per class, the two classes' solves making up the pooled ones
    assert [a["vehicle"] for a in res["settings"]["nmpc_agents"]] == [True, False]
    for key in (k for k in KEYS if k.startswith("nmpc_")):
        assert res[f"{key}_vehicle"]["n"] + res[f"{key}_robot"]["n"] == res[key]["n"]
        # Fatrop times the same solves under its own keys
        assert res[f"{key}_fatrop"]["n"] == res[key]["n"]
        assert res[f"{key}_fatrop_vehicle"]["n"] == res[f"{key}_vehicle"]["n"]
    # every decision OSQP was called on is one solve at least (two: the hard phase, then the relaxed one)
    cfg = res["settings"]
    assert res.get("cbf_osqp_qp", {"n": 0})["n"] <= cfg["cbf_osqp_solves"]
    assert 0 <= cfg["cbf_osqp_fallbacks"] <= cfg["cbf_osqp_solves"]
    agree = res["settings"]["nmpc_solver_agreement"]["fatrop"]
    assert agree["solves"] == res["nmpc_h10_cold"]["n"] and agree["feasible_differs"] == 0
    assert agree["max_first_action_diff"] < 1e-3
    assert res["settings"]["nmpc_feasible_share"]["h10_fatrop"] == res["settings"]["nmpc_feasible_share"]["h10"]
    for bad in ("fatrop", "ipopt,bogus", "ipopt,ipopt", "", "ipopt,ipopt+fatrop"):
        assert main([*args, "--nmpc-solver", bad]) == 2
