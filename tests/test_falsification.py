"""The falsification engine: search space, samplers, robustness, FCL confirmation, campaigns, CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import sqlite3
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import falsification.backends as backends_mod
import falsification.store as store_mod
import sim.render as render_module
from controllers.scripted import scripted_action
from dmps_verify.cli import main
from dmps_verify.compare import pick_states
from dmps_verify.falsify import (
    campaign_fingerprint,
    choose_controller,
    divergence_scorer,
    divergence_stage,
    replay_record,
)
from dmps_verify.policies import default_policy
from dmps_verify.simulate import run_episodes
from falsification.backends import chunks
from falsification.campaign import (
    CampaignConfig,
    clopper_pearson,
    counterexample_notes,
    repeat_summary,
    run_campaign,
)
from falsification.confirm import confirm
from falsification.rollout import EpisodeRecord, rollout
from falsification.samplers import SAMPLERS, make_sampler
from falsification.space import HEADWAY_MARGIN_M, SpawnSpace
from falsification.store import CampaignError, CampaignStore
from sim.config import RobotParams, SimConfig
from sim.geometry import pairwise_signed_distance
from sim.map import arterial_map
from sim.reward import pair_weights
from sim.scenario import AgentSpec, Scenario, generate
from sim.state import ACTIVE, COLLIDED, WAITING

CFG = SimConfig()


def scripted(batch, state, obs):
    return scripted_action(batch, state, CFG)


# ---- search space -------------------------------------------------------------------------------


def test_repair_gives_the_follower_its_headway():
    # Two robots entering corridor 0 in one direction, the first at 1.0 m/s: at u = (0.1, 0.12) they
    # are due at 1.0 s and 1.2 s; the second waits for the first to clear its own length plus the
    # margin, (0.7 + 0.1) m / 1.0 m/s = 0.8 s, so it enters at 1.8 s. The vehicle is untouched.
    base = Scenario(
        (
            AgentSpec("robot", 0.0, 0, 1, 1.0),
            AgentSpec("robot", 5.0, 0, 1, 1.2),
            AgentSpec("vehicle", 0.0, 0, 1, 10.0),
        )
    ).validate()
    space = SpawnSpace(base)
    t = space.spawn_times(np.array([0.1, 0.12, 0.5]))
    assert RobotParams().length_m == 0.7 and HEADWAY_MARGIN_M == 0.1
    np.testing.assert_allclose(t, [1.0, 1.8, 5.0])
    assert space.scenario(np.array([0.1, 0.12, 0.5])).agents[1].spawn_t_s == pytest.approx(1.8)
    # The follower pushed past the 10 s bound: no valid episode.
    assert space.scenario(np.array([0.99, 0.995, 0.5])) is None


@settings(max_examples=60)
@given(seed=st.integers(0, 50), u=st.lists(st.floats(0.0, 1.0), min_size=25, max_size=25))
def test_every_point_names_a_valid_scenario_or_none(seed, u):
    base = generate("dense", seed)
    space = SpawnSpace(base)
    scen = space.scenario(np.array(u))
    if scen is None:
        return
    scen.validate()  # raises on any spawn overlap or bound
    for a, b in zip(scen.agents, base.agents, strict=True):
        assert (a.kind, a.route, a.direction, a.speed_mps) == (b.kind, b.route, b.direction, b.speed_mps)
        assert 0.0 <= a.spawn_t_s <= 10.0
    assert space.scenario(np.array(u)) == scen  # deterministic


def test_space_rejects_a_point_of_the_wrong_shape():
    with pytest.raises(ValueError, match="shape"):
        SpawnSpace(generate("light", 0)).spawn_times(np.zeros(3))


# ---- samplers -----------------------------------------------------------------------------------


def _sphere(x):
    return ((x - np.linspace(0.2, 0.8, x.shape[-1])) ** 2).sum(-1)


def _search(name, generations=30, pop=32, dim=10, seed=0):
    s = make_sampler(name, dim, seed)
    asked, best = [], math.inf
    for _ in range(generations):
        x = s.ask(pop)
        v = _sphere(x)
        s.tell(x, v)
        asked.append(x)
        best = min(best, float(v.min()))
    return np.concatenate(asked), best


@pytest.mark.parametrize("name", SAMPLERS)
def test_samplers_are_seeded_and_stay_in_the_cube(name):
    a, _ = _search(name, generations=5)
    b, _ = _search(name, generations=5)
    c, _ = _search(name, generations=5, seed=1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.min() >= 0.0 and a.max() <= 1.0


def test_adaptive_samplers_find_the_minimum_random_ones_do_not():
    # 960 points on a 10-D quadratic with minimum 0: uniform search gets about 0.1, both adaptive
    # samplers under 1e-3 (measured 3.7e-4 and 3.0e-4).
    uniform = _search("uniform")[1]
    assert uniform > 0.03
    assert _search("cross-entropy")[1] < 0.01
    assert _search("cmaes")[1] < 0.01


def test_adaptive_samplers_accept_points_without_an_episode():
    for name in ("cross-entropy", "cmaes"):
        s = make_sampler(name, 4, 0)
        for _ in range(3):
            x = s.ask(8)
            v = _sphere(x)
            v[::3] = math.inf
            s.tell(x, v)
        assert np.all(np.isfinite(s.ask(8)))


def test_clopper_pearson_golden_values():
    # FIELD_NOTES.md: 10 in 10,000 gives [4.8e-4, 1.84e-3]. With none, the two-sided upper bound is
    # 1 - 0.025^(1/n) = 3.69e-4 (the one-sided "rule of three" 3/n is 3.0e-4).
    lo, hi = clopper_pearson(10, 10_000)
    assert lo == pytest.approx(4.8e-4, rel=0.01) and hi == pytest.approx(1.84e-3, rel=0.01)
    assert clopper_pearson(0, 10_000) == (0.0, pytest.approx(1 - 0.025 ** (1 / 10_000)))
    assert clopper_pearson(5, 5)[1] == 1.0


# ---- rollouts and robustness ---------------------------------------------------------------------


def test_robustness_is_the_simulators_and_traces_do_not_depend_on_the_batch():
    scens = [generate("medium", k) for k in range(4)]
    recs = rollout(scens, scripted, CFG, 6, 9)
    ref = run_episodes(scens, scripted, CFG, batch_size=4).outcomes.robustness_m
    np.testing.assert_array_equal([r.robustness_m for r in recs], ref)
    for r in recs:
        # weighted = min d / d_safe with d_safe in {2, 3} m, so it is at most the plain minimum's ratio
        # (in float32, the simulator's arithmetic)
        d = np.float32(r.robustness_m)
        assert r.weighted <= max(d / np.float32(2.0), d / np.float32(3.0))
        assert r.vr_robustness_m >= r.robustness_m
    alone = rollout([scens[2]], scripted, CFG, 6, 9)[0]
    assert alone.trace_sha256() == recs[2].trace_sha256()
    # Each trace stops at its own episode's end: someone still waits or drives one pose before it.
    for r in recs:
        assert len(r.poses) == CFG.max_steps + 1 or np.isin(r.status[-2], (WAITING, ACTIVE)).any()
        assert len(r.poses) == CFG.max_steps + 1 or not np.isin(r.status[-1], (WAITING, ACTIVE)).any()


def test_the_three_robustness_minima_are_those_of_the_recorded_trace():
    # Recomputed from the trace alone: the poses, and who acted in the step that produced each pose (active
    # at the pose before), over every pair that both acted; the rollout takes them from the step's distances.
    policy = default_policy()
    recs = rollout([generate("dense", k) for k in range(3)], policy, policy.cfg, 10, 15)
    _, d_safe = pair_weights(torch.from_numpy(recs[0].is_vehicle), policy.cfg.reward, torch.float32)
    for r in recs:
        poses = torch.from_numpy(r.poses)
        half = torch.from_numpy(r.half).expand(*poses.shape[:-1], 2)
        sd = pairwise_signed_distance(poses[..., :2], poses[..., 2], half)
        acted = torch.from_numpy(np.vstack((np.zeros((1, r.status.shape[1]), bool), r.status[:-1] == ACTIVE)))
        both = acted[:, :, None] & acted[:, None, :]
        vr = torch.from_numpy(r.is_vehicle[:, None] != r.is_vehicle[None, :])
        inf = torch.tensor(math.inf)
        assert r.robustness_m == float(torch.where(both, sd, inf).amin())
        assert r.vr_robustness_m == float(torch.where(both & vr, sd, inf).amin())
        assert r.weighted == float(torch.where(both, sd / d_safe, inf).amin())
    assert any(r.vr_robustness_m > r.robustness_m for r in recs) and all(math.isfinite(r.weighted) for r in recs)


# ---- FCL confirmation ----------------------------------------------------------------------------


def _record(xs_vehicle, status_vehicle, collided):
    """A vehicle (slot 0) driving along y = 0 through a robot standing at the origin (slot 1)."""
    t = len(xs_vehicle)
    poses = np.zeros((t, 2, 3), np.float32)
    poses[:, 0, 0] = xs_vehicle
    status = np.stack([status_vehicle, [ACTIVE] * t], 1).astype(np.int8)
    return EpisodeRecord(
        poses=poses,
        status=status,
        is_vehicle=np.array([True, False]),
        half=np.array([[2.35, 0.95], [0.35, 0.3]], np.float32),
        slot_agent=np.array([0, 1]),
        robustness_m=math.nan,
        vr_robustness_m=math.nan,
        weighted=math.nan,
        collided=collided,
        vr_collided=collided,
        batch_size=1,
        row=0,
    )


def test_confirm_verdicts():
    # Tunnelling: x = -6 -> +6 in one step; neither pose overlaps (gap 6 - 2.35 - 0.35 = 3.3 m), the sweep does.
    swept = confirm(_record([-6.0, 6.0], [ACTIVE, ACTIVE], collided=False))
    assert swept.verdict == "swept" and swept.contacts[0].kind == "swept"
    assert swept.contacts[0].pair == "vehicle-robot" and 0.0 < swept.contacts[0].time_of_contact < 1.0
    # Deepest at mid-step, the centres together: the overlap is the smaller half-width sum, 0.95 + 0.3 m.
    assert swept.contacts[0].depth_m == pytest.approx(-1.25) and swept.contacts[0].sampled
    # Overlap at the second pose, reported by the simulator.
    hit = confirm(_record([-6.0, -2.0], [ACTIVE, COLLIDED], collided=True))
    assert hit.verdict == "confirmed" and hit.contacts[0].kind == "discrete" and hit.contacts[0].step == 1
    # Vehicle centre at x = -2: it reaches x = +0.35, the robot's left edge is at -0.35, so 0.7 m deep in
    # x, against 1.25 m in y.
    assert hit.contacts[0].depth_m == pytest.approx(-0.7)
    # The same overlap, not reported: the simulator missed it.
    assert confirm(_record([-6.0, -2.0], [ACTIVE, ACTIVE], collided=False)).verdict == "missed"
    # A reported collision with the boxes 1.5 m apart: FCL does not confirm it.
    assert confirm(_record([-6.0, -4.2], [ACTIVE, COLLIDED], collided=True)).verdict == "unconfirmed"
    # Slow and apart: nothing.
    assert confirm(_record([-6.0, -5.9], [ACTIVE, ACTIVE], collided=False)).verdict == "clear"


# ---- campaigns ----------------------------------------------------------------------------------


def _config(**kw):
    base = {"budget": 8, "batch_size": 4, "sampler": "cmaes", "scenario": "light", "base_seed": 3}
    return CampaignConfig(**{**base, "controller": "scripted", **kw})


BASE = generate("light", 3)


def _rows(path):
    with sqlite3.connect(path / "campaign.sqlite") as db:
        return list(
            db.execute("SELECT generation, member, point, spawn_t_s, weighted, verdict, trace_sha256 FROM evals")
        )


def test_a_resumed_campaign_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    simulated = []
    real = backends_mod.rollout

    def counting(scens, *a, **k):
        simulated.append(len(scens))
        return real(scens, *a, **k)

    monkeypatch.setattr(backends_mod, "rollout", counting)
    whole = run_campaign(_config(budget=10), BASE, scripted, CFG, tmp_path / "a")
    assert sum(simulated) == 10 == whole["simulated"]
    simulated.clear()
    run_campaign(_config(budget=6), BASE, scripted, CFG, tmp_path / "b")
    again = run_campaign(_config(budget=10), BASE, scripted, CFG, tmp_path / "b")
    assert sum(simulated) == 10  # 6, then only the 4 missing: nothing simulated twice
    assert again["resumed_rows"] == 6
    assert sorted(_rows(tmp_path / "a")) == sorted(_rows(tmp_path / "b"))
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["simulated"] == 10
    # A smaller budget reads back only that many episodes and simulates none.
    simulated.clear()
    part = run_campaign(_config(budget=5), BASE, scripted, CFG, tmp_path / "a")
    assert simulated == [] and part["simulated"] == 5 and part["evaluations"] == 5 and part["resumed_rows"] == 5


def test_a_campaign_refuses_other_settings_and_a_changed_store(tmp_path):
    run_campaign(_config(), BASE, scripted, CFG, tmp_path)
    with pytest.raises(CampaignError, match="sampler"):
        run_campaign(_config(sampler="uniform"), BASE, scripted, CFG, tmp_path)
    with pytest.raises(CampaignError, match="code"):  # stored rows made by other code are not mixed in
        run_campaign(_config(code="changed"), BASE, scripted, CFG, tmp_path)
    with sqlite3.connect(tmp_path / "campaign.sqlite") as db:
        db.execute("UPDATE evals SET point = '[0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5]' WHERE idx = 5")
    with pytest.raises(CampaignError, match="differs from the stored one"):
        run_campaign(_config(budget=12), BASE, scripted, CFG, tmp_path)


def test_uniform_campaign_estimates_the_failure_probability(tmp_path):
    s = run_campaign(_config(sampler="uniform"), BASE, scripted, CFG, tmp_path)
    fp = s["failure_probability"]
    assert fp["of"] == s["simulated"] == 8
    assert fp["count"] == s["confirmed_collisions"] == s["verdicts"].get("confirmed", 0)
    assert fp["ci95"][0] <= fp["value"] <= fp["ci95"][1]
    assert "failure_probability" not in run_campaign(_config(), BASE, scripted, CFG, tmp_path / "cma")


# ---- CLI ------------------------------------------------------------------------------------------


def test_cli_falsify_then_replay_to_the_identical_trace(tmp_path, capsys):
    out = tmp_path / "camp"
    args = ["falsify", "--budget", "8", "--batch-size", "4", "--scenario", "light", "--base-seed", "3"]
    assert main([*args, "--controller", "scripted", "--sampler", "uniform", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["config"]["code"] == campaign_fingerprint()  # a resume under changed code is refused
    files = sorted((out / "counterexamples").glob("ce_*.json"))
    # The command it prints to look at one: the least robust episode's file where that is a counterexample.
    hint = capsys.readouterr().out.split("dmps-verify replay ")[-1].split()
    best = out / "counterexamples" / f"ce_{summary['best']['eval_idx']:06d}.json"
    assert Path(hint[0]) == (best if best in files else files[0])
    assert hint[1:] == ["--controller", "scripted", "--render", "png", "--out", str(out)]
    assert len(files) == summary["verdicts"].get("confirmed", 0) + summary["verdicts"].get("swept", 0) >= 1
    assert (out / "campaign.png").stat().st_size > 0
    exported = json.loads((out / "evals.json").read_text())
    assert len(exported["rows"]) == summary["evaluations"]
    verdict = exported["fields"].index("verdict")
    assert sum(r[verdict] == "confirmed" for r in exported["rows"]) == summary["confirmed_collisions"]
    capsys.readouterr()
    assert main(["replay", str(files[0]), "--controller", "scripted"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["identical"] and replayed["replayed_verdict"] == "confirmed"
    # --render png: the frame of the first contact, its two agents outlined.
    drawn = {}
    real = render_module.render_episode

    def spy(*a, **kw):
        drawn.update(kw, poses=a[1])
        return real(*a, **kw)

    with mock.patch.object(render_module, "render_episode", spy):
        assert main(["replay", *hint]) == 0
    rendered = json.loads(capsys.readouterr().out)
    png = Path(rendered["render"])
    assert png == out / f"{Path(hint[0]).stem}.png" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    first = min(rendered["contacts"], key=lambda c: (c["step"], c["time_of_contact"]))
    rec, _, _ = replay_record(hint[0], choose_controller("scripted", None))
    assert [int(rec.slot_agent[k]) for k in drawn["highlight"]] == [first["agent_i"], first["agent_j"]]
    assert drawn["png_step"] == first["step"] and len(drawn["poses"]) == len(rec.poses)
    assert drawn["labels"] == (str(first["agent_i"]), str(first["agent_j"]))
    # Another controller, or a file that is no counterexample: exit 2 with one line.
    assert main(["replay", str(files[0]), "--controller", "zero"]) == 2
    plain = tmp_path / "plain.json"
    BASE.save(plain)
    assert main(["replay", str(plain), "--controller", "scripted"]) == 2
    assert counterexample_notes(Scenario.load(plain)) is None
    assert counterexample_notes(Scenario.load(files[0]))["trace_sha256"] == replayed["recorded_sha256"]
    # A smaller budget on the same folder reads back its episodes only, and exports just those.
    assert (
        main(
            [*args[:1], "--budget", "3", *args[3:], "--controller", "scripted", "--sampler", "uniform"]
            + ["--out", str(out)]
        )
        == 0
    )
    assert len(json.loads((out / "evals.json").read_text())["rows"]) == 3
    assert main([*args, "--controller", "scripted", "--sampler", "halton", "--out", str(out)]) == 2
    assert "holds a campaign with sampler" in capsys.readouterr().err


@pytest.mark.parametrize("bad", [["--budget", "0"], ["--sampler", "bogus"], ["--controller", "nope"]])
def test_cli_falsify_rejects_bad_arguments(tmp_path, bad, capsys):
    assert main(["falsify", "--scenario", "light", "--out", str(tmp_path / "x"), *bad]) == 2
    assert capsys.readouterr().err.startswith("error:")
    assert not (tmp_path / "x").exists()


# ---- divergence stage ------------------------------------------------------------------------------


def test_pick_states_spreads_half_the_quota_over_pre_collision_states():
    pre = [(t, 0) for t in range(10)]
    crit = [(t, 1) for t in range(100, 110)] + pre[:3]
    # quota 5: 2 pre-collision states at linspace(0, 9, 2) -> t 0 and 9, then 3 of the 11 others at
    # linspace(0, 10, 3) -> indices 0, 5, 10 of [(100..109, 1), (1, 0), (2, 0)] (t 0 is taken).
    assert pick_states(crit, pre, 5) == [(0, 0), (9, 0), (100, 1), (105, 1), (2, 0)]
    assert pick_states(crit, [], 2) == [(100, 1), (2, 0)]


def test_divergence_stage_compares_the_least_robust_episodes(tmp_path):
    run_campaign(_config(budget=4, sampler="uniform"), BASE, scripted, CFG, tmp_path)
    with CampaignStore(tmp_path / "campaign.sqlite") as store:
        rows = store.rows()
    policy = default_policy()
    space = SpawnSpace(BASE, vehicle=policy.cfg.vehicle, robot=policy.cfg.robot)
    s = divergence_stage(rows, space, policy, 1, 2, tmp_path / "div")
    least = min(rows, key=lambda r: r.weighted)
    assert [e["eval_idx"] for e in s["episodes"]] == [least.idx]
    assert s["states"] == 2
    with open(tmp_path / "div" / "sweep.csv") as fh:
        lines = fh.read().splitlines()
    assert len(lines) == 3 and all(line.startswith(f"{least.idx},") for line in lines[1:])
    assert all(f["dmps_to_mpc"] >= 0.0 for f in s["farthest"])
    assert json.loads((tmp_path / "div" / "sweep_summary.json").read_text())["episodes"][0]["eval_idx"] == least.idx
    # The same states through Fatrop: the same verdicts, the MPC's action to the solvers' tolerance
    f = divergence_stage(rows, space, policy, 1, 2, tmp_path / "div_fatrop", nmpc_solver="fatrop")
    assert f["classification"] == s["classification"] and f["mpc_feasible"] == s["mpc_feasible"]
    for a, b in zip(f["farthest"], s["farthest"], strict=True):
        assert (a["t_s"], a["agent"]) == (b["t_s"], b["agent"])
        assert a["dmps_to_mpc"] == pytest.approx(b["dmps_to_mpc"], abs=1e-3)


def test_cli_divergence_needs_a_dmps_policy(tmp_path, capsys):
    args = ["falsify", "--scenario", "light", "--controller", "scripted", "--divergence-episodes", "1"]
    assert main([*args, "--out", str(tmp_path / "x")]) == 2
    assert "needs a DMPS policy" in capsys.readouterr().err


def test_repeat_summary_arch_figures():
    def run(seed, first, first_vr, best):
        return {
            "config": {"seed": seed, "budget": 100},
            "first_confirmed_at": first,
            "first_vehicle_robot_at": first_vr,
            "best": {"weighted": best},
        }

    rep = repeat_summary([run(0, 3, None, -0.2), run(1, None, None, 0.1), run(2, 9, 12, -0.4), run(3, 4, 4, -0.1)])
    # falsified by seeds 0, 2, 3: first hits 3, 9, 4 -> mean 16/3, median 4; vehicle-robot 12 and 4 -> median 8
    assert rep["falsified_runs"] == "3/4" and rep["vehicle_robot_falsified_runs"] == "2/4"
    assert rep["first_confirmed_mean"] == pytest.approx(16 / 3) and rep["first_confirmed_median"] == 4.0
    assert rep["first_vehicle_robot_median"] == 8.0 and rep["best_weighted"] == [-0.2, 0.1, -0.4, -0.1]


def test_cli_repeats_runs_one_campaign_per_seed(tmp_path):
    out = tmp_path / "rep"
    args = ["falsify", "--budget", "4", "--batch-size", "4", "--scenario", "light", "--base-seed", "3"]
    assert (
        main(
            [*args, "--controller", "scripted", "--sampler", "sobol", "--repeats", "2", "--seed", "5"]
            + ["--out", str(out)]
        )
        == 0
    )
    rep = json.loads((out / "repeats.json").read_text())
    assert rep["seeds"] == [5, 6]
    for seed, first in zip(rep["seeds"], rep["first_confirmed"], strict=True):
        assert json.loads((out / f"seed{seed}" / "summary.json").read_text())["first_confirmed_at"] == first


def test_paired_script_counts_discordant_episodes(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    args = ["falsify", "--budget", "4", "--batch-size", "4", "--scenario", "light", "--base-seed", "3"]
    for ctl in ("scripted", "zero"):
        assert main([*args, "--sampler", "uniform", "--controller", ctl, "--out", str(tmp_path / ctl)]) == 0
    out = tmp_path / "paired.json"
    done = subprocess.run(
        [sys.executable, str(root / "scripts/falsify_paired.py"), str(tmp_path / "scripted"), str(tmp_path / "zero")]
        + ["--json", str(out)],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    res = json.loads(out.read_text())

    def hits(name):
        doc = json.loads((tmp_path / name / "evals.json").read_text())
        col = {f: k for k, f in enumerate(doc["fields"])}
        return [r[col["verdict"]] == "confirmed" for r in doc["rows"]]

    a, b = hits("scripted"), hits("zero")
    zero = res["rows"][1]["collision"]
    assert res["episodes"] == 4 and zero["count"] == sum(b)
    assert zero["first_only"] == sum(x and not y for x, y in zip(a, b, strict=True))
    assert zero["this_only"] == sum(y and not x for x, y in zip(a, b, strict=True))
    assert res["rows"][0]["collision"]["first_only"] == 0 == res["rows"][0]["collision"]["this_only"]
    # An adaptive sampler's episodes depend on the controller: refused.
    assert main([*args, "--sampler", "cmaes", "--controller", "zero", "--out", str(tmp_path / "cma")]) == 0
    bad = subprocess.run(
        [sys.executable, str(root / "scripts/falsify_paired.py"), str(tmp_path / "scripted"), str(tmp_path / "cma")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "not paired" in bad.stderr


def test_speed_search_maps_into_the_generators_range():
    base = generate("dense", 4)
    space = SpawnSpace(base, search_speeds=True)
    n = len(base.agents)
    assert space.dim == 2 * n
    u = np.full(2 * n, 0.3)
    u[n:] = 0.0
    # speed coordinate 0 -> half the top speed, to 1 mm/s: 13.89 / 2 = 6.945 m/s for vehicles; 1.389 / 2 = 0.6945 for
    # robots, which is 0.69449999... in binary, so 0.694
    assert set(space.speeds_mps(u)) == {6.945, 0.694}
    u[n:] = 1.0
    assert set(space.speeds_mps(u)) == {13.89, 1.389}
    rng = np.random.default_rng(0)
    valid = 0
    for _ in range(100):
        scen = space.scenario(rng.random(2 * n))
        if scen is None:
            continue
        valid += 1
        for a, b in zip(scen.agents, base.agents, strict=True):
            top = 13.89 if a.kind == "vehicle" else 1.389
            assert (a.kind, a.route, a.direction) == (b.kind, b.route, b.direction)
            assert 0.5 * top - 1e-3 <= a.speed_mps <= top
    assert valid > 50


def test_a_speed_campaign_is_another_campaign(tmp_path):
    s = run_campaign(_config(budget=4, search_speeds=True), BASE, scripted, CFG, tmp_path)
    assert s["simulated"] == 4 and s["config"]["search_speeds"]
    with pytest.raises(CampaignError, match="search_speeds"):
        run_campaign(_config(budget=4), BASE, scripted, CFG, tmp_path)


def test_route_search_picks_lanes_and_one_direction_per_corridor():
    base = generate("dense", 4)
    n, world = len(base.agents), arterial_map()
    space = SpawnSpace(base, search_speeds=True, search_routes=True)
    assert space.dim == 3 * n and SpawnSpace(base, search_routes=True).dim == 2 * n
    u = np.full(3 * n, 0.3)
    u[2 * n :] = 0.0  # first lane; first corridor, direction +1
    assert {(a.kind, r) for a, r in zip(base.agents, space.routes(u), strict=True)} == {
        ("vehicle", (0, world.lanes[0].direction)),
        ("robot", (0, 1)),
    }
    u[2 * n :] = 1.0  # last lane; last corridor, direction -1
    last = (len(world.lanes) - 1, world.lanes[-1].direction), (len(world.corridors) - 1, -1)
    assert set(space.routes(u)) == set(last)
    # Robots drawn onto one corridor in both directions take the first robot's.
    robots = [k for k, a in enumerate(base.agents) if a.kind == "robot"]
    u[2 * n :] = 0.0
    u[2 * n + robots[1]] = 1.5 / (2 * len(world.corridors))  # corridor 0, direction -1
    assert space.routes(u)[robots[1]] == (0, 1)
    rng = np.random.default_rng(1)
    valid, moved = 0, 0
    for _ in range(100):
        scen = space.scenario(rng.random(3 * n))
        if scen is None:
            continue
        valid += 1  # validate() ran: lanes' directions hold, no corridor is travelled both ways
        moved += sum(a.route != b.route for a, b in zip(scen.agents, base.agents, strict=True))
        seen = {}
        for a in scen.agents:
            if a.kind == "robot":
                assert seen.setdefault(a.route, a.direction) == a.direction
    assert valid > 50 and moved > 0


def test_a_route_campaign_is_another_campaign(tmp_path):
    s = run_campaign(_config(budget=4, search_routes=True), BASE, scripted, CFG, tmp_path)
    assert s["simulated"] == 4 and s["config"]["search_routes"]
    with pytest.raises(CampaignError, match="search_routes"):
        run_campaign(_config(budget=4), BASE, scripted, CFG, tmp_path)
    out = tmp_path / "cli"
    args = ["falsify", "--budget", "2", "--batch-size", "2", "--scenario", "light", "--base-seed", "3"]
    assert main([*args, "--controller", "scripted", "--search-routes", "--out", str(out)]) == 0
    assert json.loads((out / "summary.json").read_text())["config"]["search_routes"]


def test_chunks_split_a_batch_contiguously():
    assert [list(r) for r in chunks(5, 2)] == [[0, 1, 2], [3, 4]]
    assert [list(r) for r in chunks(2, 4)] == [[0], [1]]
    assert [len(r) for r in chunks(64, 3)] == [22, 21, 21]


def test_a_campaign_on_ray_equals_the_local_one_and_replays_its_chunks(tmp_path, capsys):
    # The scripted controller's traces do not depend on the batch, so the two backends must agree bit for bit;
    # each Ray actor simulates a chunk of the batch, and the counterexample records that chunk's layout.
    pytest.importorskip("ray")
    args = ["falsify", "--budget", "4", "--batch-size", "4", "--scenario", "light", "--base-seed", "3"]
    args += ["--controller", "scripted", "--sampler", "uniform"]
    assert main([*args, "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--backend", "ray", "--workers", "2", "--out", str(tmp_path / "ray")]) == 0
    local, ray_rows = _rows(tmp_path / "local"), _rows(tmp_path / "ray")
    assert ray_rows == local
    summary = json.loads((tmp_path / "ray" / "summary.json").read_text())
    assert summary["backend"] == {"backend": "ray", "workers": 2, "threads": 1, "address": None}
    assert summary["threads"]["episodes"] == 1 == summary["versions"]["torch_threads"]
    files = sorted((tmp_path / "ray" / "counterexamples").glob("ce_*.json"))
    assert files
    notes = json.loads(files[0].read_text())["notes"]["falsification"]
    assert notes["batch_size"] == 2 and notes["torch_threads"] == 1
    capsys.readouterr()
    assert main(["replay", str(files[0]), "--controller", "scripted"]) == 0
    assert json.loads(capsys.readouterr().out)["identical"]
    # A Ray run resumed on the local backend reads its rows back and simulates nothing more.
    assert main([*args, "--out", str(tmp_path / "ray")]) == 0
    assert json.loads((tmp_path / "ray" / "summary.json").read_text())["resumed_rows"] == 4


def _state(d, safe_mpc=True, safe_dmps=True, cls="safe and close"):
    return {"dmps_to_mpc": d, "safe_mpc": safe_mpc, "safe_dmps": safe_dmps, "classification": cls}


def test_the_divergence_objective_is_maximised_and_read_back(tmp_path, monkeypatch):
    # A scorer that returns minus the weighted robustness makes maximising the divergence the same search as
    # minimising the robustness: CMA-ES must propose the very same points.
    calls = []

    def scorer(scens, recs):
        calls.append(len(scens))
        return [(-r.weighted, [_state(-r.weighted)]) for r in recs]

    plain = run_campaign(_config(budget=8), BASE, scripted, CFG, tmp_path / "r")
    div = run_campaign(_config(budget=8, objective="divergence"), BASE, scripted, CFG, tmp_path / "d", scorer=scorer)
    assert [r[:3] for r in _rows(tmp_path / "r")] == [r[:3] for r in _rows(tmp_path / "d")]
    assert sum(calls) == 8 and plain["best"] == div["best"]
    d = div["divergence"]
    assert d["episodes"] == d["states"] == d["mpc_feasible_states"] == 8
    assert d["best"]["divergence"] == pytest.approx(-plain["best"]["weighted"])
    assert d["top_states"][0]["dmps_to_mpc"] == d["best"]["divergence"]
    # Resumed: read back with its divergence, the scorer not called again.
    calls.clear()
    again = run_campaign(_config(budget=8, objective="divergence"), BASE, scripted, CFG, tmp_path / "d", scorer=scorer)
    assert calls == [] and again["divergence"] == d
    with pytest.raises(CampaignError, match="objective"):
        run_campaign(_config(budget=8), BASE, scripted, CFG, tmp_path / "d")
    with pytest.raises(ValueError, match="scorer"):
        run_campaign(_config(objective="divergence"), BASE, scripted, CFG, tmp_path / "x")


def test_a_uniform_divergence_campaign_estimates_how_often_corrections_are_unsafe(tmp_path):
    # Canned states: every third scored episode holds an unsafe correction (one class or the other), the rest
    # only safe states or none the MPC can save, which must not count.
    seen = []

    def scorer(scens, recs):
        out = []
        for _ in recs:
            n = len(seen)
            seen.append(n)
            bad = ("under-corrected", "wrong direction")[n % 2] if n % 3 == 0 else None
            states = [_state(0.1), _state(0.8, safe_mpc=False, safe_dmps=False, cls="no safe action")]
            if bad:
                states.append(_state(0.4, safe_dmps=False, cls=bad))
            for s in states:  # the scorer's mark: episodes 1 and 4 were found on a different trace
                s["trace_identical"] = n not in (1, 4)
            out.append((0.4 if bad else 0.1, states))
        return out

    summary = run_campaign(
        _config(budget=9, sampler="uniform", objective="divergence"), BASE, scripted, CFG, tmp_path / "u", scorer=scorer
    )
    m = summary["divergence"]["unsafe_correction_probability"]
    assert (m["count"], m["of"]) == (3, 9) and m["value"] == pytest.approx(1 / 3)
    assert m["ci95"] == pytest.approx(list(clopper_pearson(3, 9)))
    with sqlite3.connect(tmp_path / "u" / "campaign.sqlite") as db:
        flagged = [r[0] for r in db.execute("SELECT idx FROM evals WHERE divergence = 0.4 ORDER BY idx")]
    assert m["eval_idx"] == flagged
    assert summary["divergence"]["trace_identical"] == {"episodes": 7, "of": 9}
    # An adaptive sampler estimates nothing.
    cm = run_campaign(_config(objective="divergence"), BASE, scripted, CFG, tmp_path / "c", scorer=scorer)
    assert "unsafe_correction_probability" not in cm["divergence"]


def test_the_divergence_scorer_takes_the_largest_feasible_state(monkeypatch):
    from dmps_verify import compare

    canned = {
        "a": [_state(0.3), _state(0.9, safe_mpc=False, cls="no safe action"), _state(0.5, safe_dmps=False)],
        "b": [_state(0.7, safe_mpc=False, cls="no safe action")],
        "c": [],
    }

    class Record:  # the campaign's trace of an episode: the same as the scorer's but for "b"
        def __init__(self, name):
            self.name = name

        def trace_sha256(self):
            return "other" if self.name == "b" else f"sha-{self.name}"

    def record_episodes(scens, policy):
        return [f"recording-{s}" for s in scens]

    solvers, wides = [], []

    def sweep(scens, labels, policy, max_states, progress=None, recordings=None, nmpc=None):
        assert max_states == 3 and recordings == [f"recording-{scens[0]}"]
        solvers.append(nmpc.solver)
        wides.append(nmpc.wide_search)
        rows = [{"episode": labels[0], **r} for r in canned[scens[0]]]
        return rows, [{"critical": 1, "pre_collision": 0, "trace_sha256": f"sha-{scens[0]}"}]

    monkeypatch.setattr(compare, "record_episodes", record_episodes)
    monkeypatch.setattr(compare, "sweep", sweep)
    seen = []
    score = divergence_scorer(None, 3, seen.append)
    out = score(["a", "b", "c"], [Record(n) for n in "abc"])
    assert [v for v, _ in out] == [0.5, 0.0, 0.0]  # the MPC-infeasible states never count
    assert out[0][1] == [{**r, "trace_identical": True} for r in canned["a"]] and seen == [3, 4, 4]
    assert out[1][1] == [{**canned["b"][0], "trace_identical": False}]
    assert solvers == ["ipopt"] * 3
    divergence_scorer(None, 3, nmpc_solver="fatrop")(["a"], [Record("a")])
    assert solvers[-1] == "fatrop" and not any(wides)
    divergence_scorer(None, 3, nmpc_solver="fatrop", wide_search=True)(["a"], [Record("a")])
    assert wides[-1] is True


def test_the_nmpc_solver_is_part_of_a_divergence_campaigns_identity(tmp_path):
    """Left out at its default (older campaigns resume) and for the robustness objective, which runs no NMPC."""
    assert "nmpc_solver" not in _config(objective="divergence").identity(BASE)
    assert "nmpc_solver" not in _config(nmpc_solver="fatrop").identity(BASE)
    assert _config(objective="divergence", nmpc_solver="fatrop").identity(BASE)["nmpc_solver"] == "fatrop"
    with pytest.raises(ValueError, match="nmpc_solver"):
        _config(nmpc_solver="snopt")

    def scorer(scens, records):
        return [(0.0, []) for _ in scens]

    fatrop = _config(budget=4, objective="divergence", nmpc_solver="fatrop")
    summary = run_campaign(fatrop, BASE, scripted, CFG, tmp_path, scorer=scorer)
    assert summary["config"]["nmpc_solver"] == "fatrop"
    with pytest.raises(CampaignError, match="nmpc_solver"):
        run_campaign(_config(budget=8, objective="divergence"), BASE, scripted, CFG, tmp_path, scorer=scorer)
    assert "nmpc_wide_search" not in _config(objective="divergence").identity(BASE)
    assert "nmpc_wide_search" not in _config(nmpc_wide_search=True).identity(BASE)
    wide = _config(budget=4, objective="divergence", nmpc_solver="fatrop", nmpc_wide_search=True)
    assert wide.identity(BASE)["nmpc_wide_search"] is True
    with pytest.raises(CampaignError, match="nmpc_wide_search"):
        run_campaign(wide, BASE, scripted, CFG, tmp_path, scorer=scorer)


def test_an_older_campaign_database_gains_the_divergence_columns(tmp_path):
    path = tmp_path / "campaign.sqlite"
    with sqlite3.connect(path) as db:
        db.executescript(
            store_mod.SCHEMA.replace("    divergence REAL,", "").split("    states TEXT,")[0]
            + "    UNIQUE (generation, member)\n);"
        )
        cols = {r[1] for r in db.execute("PRAGMA table_info(evals)")}
        assert "divergence" not in cols and "states" not in cols
        db.execute("INSERT INTO evals (idx, generation, member, point) VALUES (0, 0, 0, '[0.5]')")
    with CampaignStore(path) as store:
        (row,) = store.rows()
        assert row.divergence is None and row.states == [] and not row.valid


def test_cli_divergence_objective_needs_a_dmps_policy(tmp_path, capsys):
    args = ["falsify", "--scenario", "light", "--controller", "scripted", "--objective", "divergence"]
    assert main([*args, "--out", str(tmp_path / "x")]) == 2
    assert "--objective divergence needs a DMPS policy" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_divergence_campaign_against_dmps(tmp_path):
    out = tmp_path / "div"
    args = ["falsify", "--budget", "2", "--batch-size", "2", "--scenario", "light", "--base-seed", "0"]
    assert main([*args, "--objective", "divergence", "--states-per-episode", "1", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["divergence"]["states"] >= 1 and summary["config"]["objective"] == "divergence"
    doc = json.loads((out / "evals.json").read_text())
    assert doc["fields"][-1] == "divergence" and any(r[-1] is not None for r in doc["rows"])
    sweep = json.loads((out / "divergence" / "sweep_summary.json").read_text())
    assert sweep["states"] == summary["divergence"]["states"]


def test_a_dmps_counterexample_replays_to_its_trace(tmp_path, capsys):
    # DMPS-MAPPO's trace depends on the batch layout in the last bits (module doc of falsification.rollout), so
    # this is the controller the recorded layout matters for. Light traffic, 4 episodes; any counterexample will do.
    out = tmp_path / "dmps"
    args = ["falsify", "--budget", "4", "--batch-size", "4", "--scenario", "light", "--base-seed", "0"]
    assert main([*args, "--sampler", "uniform", "--out", str(out)]) == 0
    files = sorted((out / "counterexamples").glob("ce_*.json"))
    assert files, "light base seed 0 collided in half of 128 uniform episodes under DMPS-MAPPO; none in 4 is unlikely"
    capsys.readouterr()
    assert main(["replay", str(files[0])]) == 0
    assert json.loads(capsys.readouterr().out)["identical"]
    # dmps-verify compare records it the same way, so its states are those of the confirmed trace.
    from dmps_verify.compare import record_counterexample

    scen = Scenario.load(files[0])
    rec, layout = record_counterexample(scen, default_policy())
    assert layout["identical"] and layout["torch_threads"] == torch.get_num_threads()
    assert record_counterexample(dataclasses.replace(scen, notes={}), default_policy())[1] is None


def test_bench_falsify_reports_both_parts(capsys):
    assert main(["bench", "falsify", "--falsify-episodes", "1", "--repeats", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    parts = res["rollout_s_per_episode"] + res["confirm_s_per_episode"]
    assert res["rollout_s_per_episode"] > 0 and res["confirm_s_per_episode"] > 0
    assert res["episodes_per_s"] == pytest.approx(1.0 / parts) and 0 < res["confirm_share"] < 1
    assert "ray" not in res


def test_bench_falsify_times_the_same_episodes_on_ray_beside_the_local_run(capsys):
    pytest.importorskip("ray")
    assert main(["bench", "falsify", "--ray-workers", "-1"]) == 2
    args = ["bench", "falsify", "--falsify-episodes", "2", "--repeats", "2", "--ray-workers", "2", "--json"]
    assert main(args) == 0
    res = json.loads(capsys.readouterr().out)
    ray_res, samples = res["ray"], res["samples"]
    assert ray_res["backend"] == "ray" and ray_res["workers"] == 2 and ray_res["threads"] >= 1
    assert len(samples["ray_s_per_episode"]) == 2 and ray_res["s_per_episode"] > 0
    local = [r + c for r, c in zip(samples["rollout_s_per_episode"], samples["confirm_s_per_episode"], strict=True)]
    ratios = sorted(lo / ra for lo, ra in zip(local, samples["ray_s_per_episode"], strict=True))
    assert ray_res["speedup"] == pytest.approx(0.5 * (ratios[0] + ratios[1]))
