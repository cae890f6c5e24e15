"""dmps-verify compare: the record of one state, the realisable-action mapping, the CLI output."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from controllers.dmps import correct
from controllers.nmpc import problem_from_scene, realisable
from controllers.scene import cv_prediction, scene_from_agents
from dmps_verify import compare as cmp
from dmps_verify.cli import main
from dmps_verify.policies import default_policy, load_policy
from dmps_verify.recordings import load_recording, save_recording
from sim.config import SimConfig
from sim.scenario import Scenario, generate
from sim.spaces import denormalize_action

ROOT = Path(__file__).resolve().parent.parent


def confirmed_recording(seed: str, ce: str):
    """DMPS ``seed``'s policy and the saved trace (tests/data/recordings, scripts/save_recording.py) of the
    counterexample ``ce`` under docs/results/falsify: the trace whose digest the campaign's FCL check confirmed,
    whatever this machine's replay of the spawn timings gives."""
    pol = load_policy(ROOT / "dmps_verify/models/dmps" / seed, "final")
    path = ROOT / "docs/results/falsify" / ce
    rec, _ = load_recording(ROOT / "tests/data/recordings", path.stem, pol.cfg)
    assert rec.trace_sha256() == Scenario.load(path).notes["falsification"]["trace_sha256"]
    return pol, rec


CLASSES = {"safe and close", "over-corrected", "under-corrected", "wrong direction", "no safe action"}


def test_braking_while_stopped_is_realised_as_zero_acceleration():
    cfg = SimConfig()
    scene = scene_from_agents(
        [
            dict(kind="vehicle", x=0.0, y=-1.75, heading=0.0, speed=0.0),
            dict(kind="vehicle", x=20.0, y=-1.75, heading=0.0, speed=5.0),
        ],
        cfg,
    )
    p = problem_from_scene(scene, 0, np.array([-1.0, 0.2]), cv_prediction(scene, np.array([1]), 10))
    u = realisable(p, np.array([-1.0, 0.2]))
    zero_accel = (0.0 - (-2.0)) / 6.0  # the normalised zero of [-8, 4] m/s^2
    assert math.isclose(u[0], zero_accel, abs_tol=1e-12) and u[1] == 0.2
    assert realisable(p, np.array([0.5, 0.0]))[0] == 0.5  # accelerating from standstill is realisable


def test_compare_state_reports_every_measure():
    pol = default_policy()
    rec = cmp.record_episode(generate("light", 3), pol)
    t = 40
    i = int(np.nonzero(rec.scenes[t].active)[0][0])
    r = cmp.compare_state(rec, pol, t, i, alpha_grid=4)
    assert set(r["actions"]) == {"nominal", "dmps", "cbf", "mpc"}
    assert set(r["safe"]) == {"nominal", "dmps", "cbf", "mpc"}
    d = r["divergence"]
    assert d["classification"] in CLASSES
    assert d["alpha"] == pol.agents.dmps_cfg.alpha
    if r["safe"]["mpc"]:
        assert all(v is not None and np.isfinite(v) for v in r["actions"]["mpc"])
        assert d["dmps_to_mpc"] >= 0 and d["cbf_to_mpc"] >= 0
    grid = cmp.safe_set_map(rec, t, i, n=3)
    assert grid["safe"].shape == ((3, 3) if grid["vehicle"] else (1, 5))


def test_compare_cli_writes_json_and_map(tmp_path):
    rc = main(
        [
            "compare",
            "--scenario",
            "light",
            "--seed",
            "3",
            "--agent",
            "0",
            "--t",
            "4.0",
            "--grid",
            "3",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    out = json.loads((tmp_path / "compare.json").read_text())
    for key in ("actions", "safe", "divergence", "mpc", "cbf"):
        assert key in out
    assert {"status", "starts", "spread", "solve_ms"} <= set(out["mpc"])
    assert {"status", "slack", "solve_ms"} <= set(out["cbf"])
    assert (tmp_path / "safe_set.png").stat().st_size > 1000


def test_critical_states_holds_every_strongly_corrected_active_agent_and_only_active_ones():
    policy = default_policy()
    rec = cmp.record_episode(generate("light", 5), policy)
    crit = cmp.critical_states(rec, policy, correction_min=0.05)
    assert crit and len(set(crit)) == len(crit)
    assert all(rec.scenes[t].active[i] for t, i in crit)
    picked = set(crit)
    for t in range(0, len(rec.scenes), 7):  # the correction's own test, step by step, on every 7th step
        scene = rec.scenes[t]
        mask = policy.correction_mask(torch.as_tensor(scene.is_vehicle), rec.low, rec.high)
        res = correct(policy.agents.dmps, rec.obs[t][None], rec.nominal[t][None], mask)
        moved = (res.corrected[0] - rec.nominal[t]).norm(dim=-1).numpy()
        for i in np.nonzero(scene.active & (moved > 0.05))[0]:
            assert (t, int(i)) in picked
    assert len(cmp.critical_states(rec, policy, correction_min=10.0)) <= len(crit)


def test_recorded_episodes_have_the_traces_of_the_campaign_rollout_of_the_same_batch():
    # The divergence scorer finds its states on these recordings and marks them by comparing the digests, so
    # a batch recorded together must give the rollout's traces, bit for bit, each to its own end.
    from falsification.rollout import rollout

    pol = default_policy()
    scens = [generate("light", k) for k in (5, 6, 7)]
    n_v, n_r = max(len(s.vehicles) for s in scens), max(len(s.robots) for s in scens)
    recs = cmp.record_episodes(scens, pol)
    for rec, ref in zip(recs, rollout(scens, pol, pol.cfg, n_v, n_r), strict=True):
        assert rec.trace_sha256() == ref.trace_sha256()
        assert len(rec.scenes) == len(rec.obs) == len(rec.nominal) == len(rec.poses) == len(ref.poses)
    alone = rollout([scens[0]], pol, pol.cfg, len(scens[0].vehicles), len(scens[0].robots))[0]
    assert cmp.record_episode(scens[0], pol).trace_sha256() == alone.trace_sha256()


def test_both_solvers_find_every_safe_continuation_ipopt_finds_and_record_their_starts(tmp_path):
    # ipopt+fatrop runs every IPOPT start the reference runs, and Fatrop's besides: nothing safe under IPOPT
    # alone may turn unsafe, the MPC's optimum may only improve, and each start is recorded under both names.
    from controllers.nmpc import NMPCConfig

    pol = default_policy()
    rec = cmp.record_episode(generate("light", 3), pol)
    t = 40
    i = int(np.nonzero(rec.scenes[t].active)[0][0])
    ref = cmp.compare_state(rec, pol, t, i, NMPCConfig(), alpha_grid=4)
    both = cmp.compare_state(rec, pol, t, i, NMPCConfig(solver="ipopt+fatrop"), alpha_grid=4)
    assert ref["mpc"]["solver"] == "ipopt" and both["mpc"]["solver"] == "ipopt+fatrop"
    assert all(both["safe"][k] or not ref["safe"][k] for k in ref["safe"])
    names = {s["name"] for s in both["mpc"]["starts"]}
    runs = [s for s in ref["mpc"]["starts"] if not s["name"].startswith("after_")]  # the others' continuations
    assert {f"{s['name']}:ipopt" for s in runs} <= names
    assert {f"{s['name']}:fatrop" for s in runs} <= names
    after = {s["name"].partition(":")[0] for s in both["mpc"]["starts"] if s["name"].startswith("after_")}
    assert after == {f"after_{k}" for k in ("nominal", "dmps", "cbf") if both["safe"][k]}
    if ref["safe"]["mpc"]:
        best = {s["name"]: s["objective"] for s in both["mpc"]["starts"] if s["feasible"]}
        ref_best = min(s["objective"] for s in ref["mpc"]["starts"] if s["feasible"])
        assert min(best.values()) <= ref_best + 1e-9
    rc = main(
        ["compare", "--scenario", "light", "--seed", "3", "--agent", str(i), "--t", "4.0", "--grid", "3"]
        + ["--nmpc-solver", "ipopt+fatrop", "--out", str(tmp_path)]
    )
    assert rc == 0
    assert json.loads((tmp_path / "compare.json").read_text())["mpc"]["solver"] == "ipopt+fatrop"


def test_the_oracle_alpha_is_the_first_safe_alpha_on_a_scan_that_holds_dmps_own():
    grad = np.array([0.06, 0.04])  # a move of 4 is alpha 55; the coarse scan's first alpha is 2.3
    calls = []

    def safe_between(*spans):
        def at(al):
            calls.append(al)
            return any(lo <= al <= hi for lo, hi in spans)

        return at

    # Safe just below DMPS's alpha of 0.3, unsafe after, safe again far out: the oracle lies at or below 0.3.
    al = cmp.oracle_alpha(safe_between((0.22, 0.35), (20.0, 99.0)), grad, 0.3, False)
    assert 0.22 <= al <= 0.25 + 1e-12 and al <= 0.3
    assert cmp.oracle_alpha(safe_between((3.0, 99.0)), grad, 0.3, False) == pytest.approx(3.0, abs=55 / 24 / 2**8)
    assert cmp.oracle_alpha(safe_between(), grad, 0.3, False) is None
    assert cmp.oracle_alpha(safe_between(), grad, 0.3, True) == 0.0
    assert cmp.oracle_alpha(safe_between((0.0, 1.0)), np.zeros(2), 0.3, False) is None
    calls.clear()
    cmp.oracle_alpha(safe_between(), grad, 0.3, False)
    assert 0.3 in calls and len(calls) == 24 + 6
    # DMPS's action found safe by a wider test than safe_at's: the oracle stops at DMPS's alpha at the latest.
    assert 0.25 <= cmp.oracle_alpha(safe_between(), grad, 0.3, False, used_safe=True) <= 0.3
    assert cmp.oracle_alpha(safe_between((0.1, 99.0)), grad, 0.3, False, used_safe=True) == pytest.approx(0.1, abs=1e-3)


def test_the_second_pass_finds_the_continuation_three_starts_missed_after_dmps_action():
    """Seed 2's uniform divergence campaign, eval 150, vehicle 7 at 8.3 s: after DMPS's action no start of the first
    pass (three, through IPOPT and Fatrop) is feasible; the second pass (NMPCConfig.wide_search) finds a
    continuation that the exact model and FCL both pass (docs/RESULTS.md). The state is the confirmed trace's,
    saved (``confirmed_recording``), since a replay on another CPU drifts from it."""
    from controllers.nmpc import NMPCConfig, safe_continuation

    pol, rec = confirmed_recording("seed2", "solver-disagreement/seed2_ce_000150.json")
    t, i = 83, 7
    mask = pol.correction_mask(torch.as_tensor(True), rec.low[i], rec.high[i])
    a_d = correct(pol.agents.dmps, rec.obs[t][i][None], rec.nominal[t][i][None], mask).corrected[0].double().numpy()
    wide = NMPCConfig(solver="ipopt+fatrop", wide_search=True)
    p = cmp._mpc_problem(rec, t, i, rec.nominal[t][i].double().numpy(), wide)
    res = safe_continuation(p, realisable(p, a_d), wide, fcl=True)
    assert res.feasible and res.extra["second_pass"] and res.fcl_clean
    assert res.best_start.startswith("second:")
    assert not any(s.feasible for s in res.starts if not s.name.startswith("second:"))
    assert len([s for s in res.starts if not s.name.startswith("second:")]) == 6


def test_a_cheaper_continuation_after_the_nominal_action_replaces_the_multi_start_optimum():
    """The CMA-ES divergence campaign's eval 50 (fifty-eighth session), vehicle 7 at 8.8 s: every free start of the
    multi-start ends at objective 0.482 or more, while the continuation after the nominal action costs 0.162 and
    the free solve from its plan 0.149 (docs/results/falsify/mpc-optimum). a* is now the cheapest feasible plan
    found, so ||a_d - a*|| measures DMPS against that optimum, not a worse local one."""
    from controllers.nmpc import NMPCConfig

    pol, rec = confirmed_recording("seed0", "mpc-optimum/cmaes_ce_000050.json")
    # The continuation after the nominal action is found by the second pass only.
    r = cmp.compare_state(rec, pol, 88, 7, NMPCConfig(solver="ipopt+fatrop", wide_search=True), alpha_grid=4)
    starts = r["mpc"]["starts"]
    multi = [s["objective"] for s in starts if s["feasible"] and not s["name"].startswith(("after_", "from_"))]
    after = {s["name"].partition(":")[0]: s["objective"] for s in starts if s["name"].startswith("after_")}
    best = min(s["objective"] for s in starts if s["feasible"])
    assert min(multi) > 0.45 and after["after_nominal"] < 0.17  # the multi-start alone misses the cheap optimum
    assert r["mpc"]["improved_by"].startswith("from_") and r["mpc"]["best_start"] == r["mpc"]["improved_by"]
    chosen = next(s for s in starts if s["name"] == r["mpc"]["best_start"])
    assert chosen["objective"] == best < after["after_nominal"]
    assert r["mpc"]["fcl_clean"] and r["safe"]["dmps"]
    a = r["actions_normalised"]
    assert r["divergence"]["dmps_to_mpc"] == pytest.approx(float(np.linalg.norm(np.subtract(a["dmps"], a["mpc"]))))
    assert r["divergence"]["dmps_to_mpc"] < 0.2  # 0.392 against the multi-start's own optimum
    row = cmp.sweep_row(0, r)
    assert row["mpc_improved_by"] == r["mpc"]["improved_by"]


def test_compare_cli_compares_the_state_of_the_saved_recording_not_of_a_replay(tmp_path, monkeypatch):
    """``--recording`` reads the trace instead of replaying the counterexample's spawn timings: a file whose
    confirmed digest is that of another episode (here light seed 3's, the file holding seed 4's timings) is
    compared at the recording's state, where a replay gives seed 4's."""
    monkeypatch.setattr(cmp, "compare_state", functools.partial(cmp.compare_state, alpha_grid=2))  # a coarse oracle
    pol = default_policy()
    rec = cmp.record_episode(generate("light", 3), pol)
    save_recording(rec, tmp_path, "ep", range(40, 41))
    notes = {"trace_sha256": rec.trace_sha256(), "batch_size": 1, "batch_row": 0}
    notes["campaign"] = {"controller": f"{pol.variant}:{pol.sha256}"}
    ce = tmp_path / "ce.json"
    dataclasses.replace(generate("light", 4), notes={"falsification": notes}).save(ce)
    i = int(np.nonzero(rec.scenes[40].active)[0][0])
    run = ["compare", "--scenario", str(ce), "--agent", str(i), "--t", "4.0", "--grid", "2"]
    assert main([*run, "--recording", str(tmp_path / "ep.json"), "--out", str(tmp_path / "saved")]) == 0
    saved = json.loads((tmp_path / "saved" / "compare.json").read_text())
    assert saved["counterexample_trace"]["recording"] == str(tmp_path / "ep")
    nominal = denormalize_action(rec.nominal[40][i].double(), rec.low[i].double(), rec.high[i].double())
    assert saved["actions_raw"]["nominal"] == pytest.approx(nominal.tolist())
    replay, layout = cmp.record_counterexample(Scenario.load(ce), pol)  # what the CLI compares without it
    assert not layout["identical"]
    assert not torch.equal(replay.obs[40][i], rec.obs[40][i])


@pytest.mark.slow
def test_compare_cli_reads_a_counterexamples_confirmed_trace_from_its_saved_recording(tmp_path, monkeypatch):
    """``--recording``: the state compared is the confirmed trace's, read from the saved recording, not a replay
    (which drifts on another CPU); the step must be one the recording holds."""
    monkeypatch.setattr(cmp, "compare_state", functools.partial(cmp.compare_state, alpha_grid=2))  # a coarse oracle
    ce = ROOT / "docs/results/falsify/mpc-optimum/cmaes_ce_000050.json"
    saved = ROOT / "tests/data/recordings/cmaes_ce_000050.safetensors"
    args = ["compare", "--scenario", str(ce), "--recording", str(saved), "--agent", "7", "--grid", "2"]
    assert main([*args, "--t", "8.8", "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "compare.json").read_text())
    trace = out["counterexample_trace"]
    assert trace["identical"] and trace["recording"] == str(saved.with_suffix("")) and trace["saved_steps"] == [88, 88]
    pol, rec = confirmed_recording("seed0", "mpc-optimum/cmaes_ce_000050.json")
    nominal = denormalize_action(rec.nominal[88][7].double(), rec.low[7].double(), rec.high[7].double())
    assert out["actions_raw"]["nominal"] == pytest.approx(nominal.tolist())
    assert main([*args, "--t", "8.6", "--out", str(tmp_path / "off")]) == 2  # step 86 is not saved
    assert not (tmp_path / "off" / "compare.json").exists()


def test_compare_cli_refuses_a_recording_that_is_not_the_counterexamples(tmp_path, capsys):
    ce = str(ROOT / "docs/results/falsify/mpc-optimum/cmaes_ce_000050.json")
    data = ROOT / "tests/data/recordings"
    run = ["compare", "--agent", "7", "--t", "8.8", "--out", str(tmp_path)]
    cases = [
        (["--scenario", ce, "--recording", str(data / "seed0_ce_000097")], "another trace"),
        (["--scenario", "light", "--recording", str(data / "cmaes_ce_000050")], "not a counterexample"),
        (
            [
                "--scenario",
                ce,
                "--recording",
                str(data / "cmaes_ce_000050"),
                "--checkpoint",
                "dmps_verify/models/dmps/seed2",
            ],
            "not the policy loaded",
        ),
        (["--scenario", ce, "--recording", str(data / "missing")], "missing"),
        (["--scenario", ce, "--recording", str(data / "cmaes_ce_000050"), "--episodes", "2"], "a sweep"),
    ]
    for extra, says in cases:
        assert main([*run, *extra]) == 2
        assert says in capsys.readouterr().err
    assert not (tmp_path / "compare.json").exists()
