"""The scripts that choose, copy and time the iterates to ship (take_iterate.py, failed_runs.py, matrix_times.py),
the delay breakdown behind docs/RESULTS.md (delay_breakdown.py), the comparison of two divergence runs
(divergence_rerun_diff.py), and where IPOPT and Fatrop disagree on a state (solver_disagreement.py)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dmps_verify.cli import main
from dmps_verify.policies import load_policy

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--steps", "4800", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1"]


def script(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / name), *args], capture_output=True, text=True)


def test_take_iterate_copies_a_snapshot_byte_for_byte_and_refuses_a_tampered_one(tmp_path):
    run, dest = tmp_path / "run", tmp_path / "ship" / "vanilla" / "seed0"
    snaps = ["--set", "snapshot_every=2", "--set", "snapshot_from=0.0"]
    assert main(["train", "--variant", "vanilla", "--out", str(run), *TINY, *snaps]) == 0
    assert (run / "snap2400.safetensors").exists()
    done = script("take_iterate.py", str(run), "snap2400", str(dest), "--selection", "sel.json")
    assert done.returncode == 0, done.stderr
    assert (dest / "final.safetensors").read_bytes() == (run / "snap2400.safetensors").read_bytes()
    doc = json.loads((dest / "final.json").read_text())
    assert doc["taken_from"] == {"run": str(run), "iterate": "snap2400", "agent_steps": 2400, "selection": "sel.json"}
    assert doc["info"]["agent_steps"] == 2400
    load_policy(dest)  # loads as a shipped checkpoint
    blob = bytearray((run / "snap4800.safetensors").read_bytes())
    blob[-1] ^= 0xFF
    (run / "snap4800.safetensors").write_bytes(bytes(blob))
    bad = script("take_iterate.py", str(run), "snap4800", str(tmp_path / "other"))
    assert bad.returncode != 0 and "SHA-256 mismatch" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "other" / "final.safetensors").exists()


def test_failed_runs_flags_a_class_under_the_floor_over_the_last_iterations(tmp_path):
    def write(name, rows):
        folder = tmp_path / name
        folder.mkdir()
        doc = {"info": {"history": rows, "agent_steps": 10, "args": {"steps": 10}}}
        (folder / "final.json").write_text(json.dumps(doc))
        return str(folder)

    early_freeze = [{"v/success_rate": 0.0, "r/success_rate": 70.0}] * 5 + [
        {"v/success_rate": 60.0, "r/success_rate": 70.0}
    ] * 20
    late_freeze = [{"v/success_rate": 60.0, "r/success_rate": 70.0}] * 20 + [
        {"v/success_rate": 60.0, "r/success_rate": 2.0}
    ] * 20
    out = script("failed_runs.py", write("a", early_freeze), write("b", late_freeze)).stdout.splitlines()
    assert out[0].endswith("ok; last 20 iterations: vehicles 60.0%, robots 70.0%")  # recovered in time
    assert "FAILED (robots under 10%)" in out[1]


def test_matrix_times_counts_only_evaluated_seeds_and_flags_those_over_the_budget(tmp_path):
    stage = tmp_path / "stage"
    (stage / "log").mkdir(parents=True)

    def seed(variant, k, wall_s, evaluated=True):
        f = stage / variant / f"seed{k}"
        f.mkdir(parents=True)
        (f / "final.json").write_text(json.dumps({"info": {"wall_s": wall_s}}))
        if evaluated:
            (f / "eval_dense_200.json").write_text("{}")

    seed("dmps", 10, 46.5 * 60)  # numeric order puts seed 10 after seed 2
    seed("dmps", 2, 20.0 * 60)
    seed("am", 0, 44.9 * 60)
    seed("am", 1, 50.0 * 60, evaluated=False)  # trained but not evaluated: not counted
    (stage / "log" / "imported_times.tsv").write_text("step\tvariant\tseed\tseconds\ntrain\tdmps\t2\t1500\n")
    (stage / "log" / "times.tsv").write_text("train\tdmps\t10\t3000\nselect\tdmps\t10\t400\n")
    done = script("matrix_times.py", "--stage", str(stage))
    assert done.returncode == 0, done.stderr
    rows = {line.split(" | ")[0].strip("| "): line for line in done.stdout.splitlines() if line.startswith("| ")}
    assert rows["dmps"] == "| dmps | seed 2 20.0 (25.0), seed 10 46.5 (50.0) | 46.5 | 10 |"
    assert rows["am"] == "| am | seed 0 44.9 (-) | 44.9 | none |"
    assert rows["vanilla"] == "| vanilla | none staged | - | - |"
    assert "3 seeds staged; minutes to the chosen iterate 20.0-46.5; 1 over 45." in done.stdout
    assert script("matrix_times.py", "--stage", str(tmp_path / "nothing")).returncode == 2


def load_script(name: str):
    """Imports ``scripts/<name>.py`` as a module, with scripts/ on the path for its ``diag_args`` import."""
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    return module


def test_delay_breakdown_splits_by_class_and_counts_time_outs_at_the_limit():
    db = load_script("delay_breakdown")
    # A finished vehicle (delay 2 s), a finished robot (6 s), a vehicle still driving at the limit (due at 30 s,
    # so 15 s of delay by 45 s), a robot that collided, and a vehicle that never entered.
    a = {
        "episode": np.array([0, 0, 0, 0, 0]),
        "is_vehicle": np.array([True, False, True, False, True]),
        "spawned": np.array([True, True, True, True, False]),
        "finished": np.array([True, True, False, False, False]),
        "collided": np.array([False, False, False, True, False]),
        "offroad": np.array([False, False, False, False, False]),
        "delay_s": np.array([2.0, 6.0, -31.0, -9.0, -40.0]),
        "due_s": np.array([10.0, 20.0, 30.0, 8.0, 39.0]),
    }
    row = db.seed_row(a, limit_s=45.0)
    assert row["delay_s"] == 4.0 and row["vehicle_delay_s"] == 2.0 and row["robot_delay_s"] == 6.0
    assert row["vehicles_finished_pct"] == 50.0 and row["robots_finished_pct"] == 50.0
    assert row["finishers_vehicle_pct"] == 50.0
    assert row["timeout_pct"] == 25.0 and row["timeout_accrued_s"] == 15.0
    assert row["with_timeouts_s"] == pytest.approx((2.0 + 6.0 + 15.0) / 3)
    assert row["vehicles_timeout_pct"] == 50.0 and row["robots_timeout_pct"] == 0.0
    assert row["vehicle_with_timeouts_s"] == pytest.approx((2.0 + 15.0) / 2) and row["robot_with_timeouts_s"] == 6.0
    # Paired: only agents both runs finish count; runs over other agents are refused.
    b = {**a, "finished": np.array([True, False, True, False, False]), "delay_s": np.array([5.0, 1.0, 3.0, 0, 0])}
    assert db.paired(a, b) == (-3.0, 1) == db.paired(a, b, vehicles=True)
    assert db.paired(a, b, vehicles=False)[1] == 0
    with pytest.raises(RuntimeError, match="same agents"):
        db.paired(a, {**b, "episode": np.array([0, 0, 0, 0, 1])})


def test_delay_breakdown_due_times_line_up_with_the_outcomes_across_batches():
    from dmps_verify.simulate import make_controller, scenarios_for
    from sim.config import SimConfig

    db = load_script("delay_breakdown")
    cfg = SimConfig()
    scenarios = scenarios_for("dense", 3, 7)
    arrays, metrics = db.agent_outcomes(scenarios, make_controller("scripted", cfg), cfg, batch_size=2)
    fin = arrays["finished"].astype(bool)
    assert fin.sum() == metrics["avg_delay_s"]["of"] > 0
    assert arrays["delay_s"][fin].mean() == pytest.approx(metrics["avg_delay_s"]["value"])
    assert (arrays["due_s"] > 0).all()
    # Due times listed in another order than the outcomes are caught.
    moved = {**arrays, "due_s": np.roll(arrays["due_s"], 1)}
    with pytest.raises(RuntimeError, match="line up"):
        db.check_alignment(moved, cfg)


def test_am_stuck_diag_tells_a_mask_hold_from_a_chosen_wait():
    import torch

    sd = load_script("am_stuck_diag")
    speed = torch.tensor([[0.0, 0.0, 0.0, 2.0, 0.04]])
    start_ok = torch.tensor([[False, True, True, False, True]])
    accel = torch.tensor([[-8.0, 0.0, 1.5, -1.0, -1.0]])
    names = [sd.STATES[k] for k in sd.classify(speed, start_ok, accel)[0].tolist()]
    assert names == ["held", "waits", "starts", "moving", "waits"]


def test_am_stuck_diag_summary_lines_up_with_the_outcomes_and_the_policy_obeys_the_mask(tmp_path):
    from dmps_verify.simulate import run_episodes, scenarios_for

    sd = load_script("am_stuck_diag")
    pol = load_policy(ROOT / "dmps_verify" / "models" / "am" / "seed0")
    probe = sd.Probe(pol)
    res = run_episodes(scenarios_for("dense", 2, 20_000_000), probe, pol.cfg, batch_size=1)
    assert len(probe.chunks) == 2
    o = res.outcomes
    top = {"vehicles": pol.cfg.vehicle.speed_max_mps, "robots": pol.cfg.robot.speed_max_mps}
    out = sd.summarize(probe, o, pol.cfg.dt_s, top)
    timed_out = o.spawned & ~o.finished & ~o.collided & ~o.offroad
    for name, cls in (("vehicles", o.is_vehicle), ("robots", ~o.is_vehicle)):
        assert out[name]["finished"]["agents"] == int((o.finished & cls).sum())
        assert out[name]["timed_out"]["agents"] == int((timed_out & cls).sum())
        for part in ("finished", "timed_out"):
            if out[name][part]["agents"]:
                assert sum(out[name][part][s] for s in sd.STATES) == pytest.approx(100.0)
                assert 0.0 < out[name][part]["speed_pct_of_max"] <= 100.0
    counts = probe.flat("counts")
    assert counts.sum() > 0 and counts.shape == (len(o.spawned), len(sd.STATES))
    # AM-MAPPO takes only actions its mask allows, so the mask the probe recomputes never forbids the
    # positive acceleration the policy picked.
    assert out["vehicles"]["against_mask_steps"] == out["robots"]["against_mask_steps"] == 0
    episode = sd.plot_standstill(probe, o, str(tmp_path / "standstill.png"), "am seed0", 20_000_000)
    assert episode in (0, 1) and (tmp_path / "standstill.png").stat().st_size > 10_000
    # Outcomes of other agents than the probe saw are refused.
    with pytest.raises(ValueError, match="outcomes hold"):
        sd.summarize(probe, res.outcomes.__class__(**{k: v[:-1] for k, v in vars(o).items()}), pol.cfg.dt_s, top)


def test_am_stuck_table_averages_over_seeds_and_names_the_seeds_that_give_a_value():
    def summary(seed_held: float, robots_out: int) -> dict:
        part = {"agents": 10, "moving": 50.0, "held": seed_held, "waits": 50.0 - seed_held, "starts": 0.0}
        robots = {
            "finished": part,
            "timed_out": {**part, "agents": robots_out, "speed_pct_of_max": 20.0},
            "at_limit": {"moving": 0.0, "held": 100.0, "waits": 0.0, "starts": 0.0},
        }
        vehicles = {"finished": part, "timed_out": {**part, "agents": 0}, "at_limit": {}}
        return {"variant": "am", "vehicles": vehicles, "robots": robots}

    rows = load_script("am_stuck_table").table([summary(30.0, 4), summary(40.0, 0)]).splitlines()[2:]
    vehicles, robots = (row.split(" | ") for row in rows)
    assert vehicles[3] == "10.0 / 0.0" and vehicles[4] == "-"
    assert robots[3] == "10.0 / 2.0"
    assert robots[4] == "30.0 (1 seed)" and robots[6] == "20.0 (1 seed)"


def test_am_stuck_diag_eager_controller_takes_the_fastest_action_its_mask_allows():

    from controllers.action_mask import action_mask, robot_actions, vehicle_actions
    from dmps_verify.simulate import scenarios_for
    from sim.config import SimConfig
    from sim.env import IntersectionEnv

    sd = load_script("am_stuck_diag")
    cfg = SimConfig()
    eager = sd.EagerUnderMask(cfg)
    env = IntersectionEnv(cfg)
    obs = env.reset(scenarios_for("dense", 2, 20_000_000))
    va, ra = vehicle_actions(), robot_actions()
    nv = int(env.batch.is_vehicle.sum())
    checked = 0
    for _ in range(60):
        mv, mr = action_mask(env.batch, env.state, cfg)
        action = eager(env.batch, env.state, obs)
        active = env.state.active
        for b, k in active[:, :nv].nonzero().tolist():
            allowed = va[mv[b, k]]
            if len(allowed) == 0:
                assert action[b, k].tolist() == [-8.0, 0.0]
                continue
            straight = allowed[allowed[:, 1] == 0]
            best = (straight if len(straight) else allowed)[:, 0].max()
            assert action[b, k, 0] == best and (not len(straight) or action[b, k, 1] == 0)
            checked += 1
        for b, k in active[:, nv:].nonzero().tolist():
            allowed = ra[mr[b, k]]
            want = allowed[:, 0].max() if len(allowed) else -1.0
            assert action[b, nv + k, 0] == want
            checked += 1
        obs = env.step(action).obs
    assert checked > 500


def _divergence_db(folder: Path, rows: list[tuple]) -> None:
    """A campaign database holding the columns divergence_rerun_diff.py reads: (idx, digest, verdict, states)."""
    import sqlite3

    folder.mkdir()
    con = sqlite3.connect(folder / "campaign.sqlite")
    con.execute("CREATE TABLE evals (idx INTEGER PRIMARY KEY, trace_sha256 TEXT, verdict TEXT, states TEXT)")
    con.executemany("INSERT INTO evals VALUES (?, ?, ?, ?)", [(i, d, v, json.dumps(s)) for i, d, v, s in rows])
    con.commit()
    con.close()


def test_divergence_rerun_diff_reports_traces_moved_states_and_unsafe_episodes(tmp_path):
    def state(source, t, cls, dist):
        return {"source": source, "t_s": t, "agent": 3, "classification": cls, "dmps_to_mpc": dist}

    safe = state("critical", 4.0, "safe and close", 0.01)
    _divergence_db(
        tmp_path / "old",
        [
            (0, "a", "confirmed", [safe, state("pre-collision", 9.0, "no safe action", float("nan"))]),
            (1, "b", "clear", [safe, state("critical", 7.0, "safe and close", 0.02)]),
            (2, "c", "confirmed", [state("pre-collision", 5.0, "under-corrected", 0.4)]),
        ],
    )
    _divergence_db(
        tmp_path / "new",
        [
            (0, "a", "confirmed", [safe, state("pre-collision", 9.0, "wrong direction", 0.8)]),
            (1, "b2", "clear", [safe, state("critical", 7.1, "safe and close", 0.02)]),
            (2, "c", "confirmed", [state("pre-collision", 5.0, "under-corrected", 0.4)]),
        ],
    )
    done = script("divergence_rerun_diff.py", str(tmp_path / "old"), str(tmp_path / "new"))
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert "same trace digest 2/3, same verdict 3/3" in out
    assert "states matched by (episode, source, order): 5; same time and agent 4" in out
    assert "moved: 2" in out  # eval 0's class, eval 1's second state taken a step later
    assert "eval 0 ('pre-collision', 0) (t 9.0 agent 3): no safe action -> wrong direction" in out
    assert "eval 1 ('critical', 1) (t 7.0 agent 3 -> t 7.1 agent 3)" in out
    assert "old 1 [2], new 2 [0, 2]" in out and "only old [], only new [0]" in out


def test_solver_disagreement_shows_a_safe_continuation_ipopt_misses():
    """Seed 0's uniform divergence campaign, eval 97 at 10.2 s, agent 5 (a vehicle): every start of IPOPT's
    continuation after DMPS's action ends in local infeasibility, while Fatrop's brake-after start returns a
    solution that the exact model and FCL both pass (docs/RESULTS.md). On the confirmed trace, saved, since a
    replay on another CPU drifts from it."""
    ce = ROOT / "docs/results/falsify/solver-disagreement/seed0_ce_000097.json"
    saved = str(ROOT / "tests/data/recordings")
    done = script(
        "solver_disagreement.py", "--recordings", saved, str(ROOT / "dmps_verify/models/dmps/seed0"), f"{ce}:10.2:5"
    )
    assert done.returncode == 0, done.stderr
    (line,) = [s for s in done.stdout.splitlines() if s.startswith("{")]
    rep = json.loads(line)
    assert rep["vehicle"] and rep["trace_identical"] and rep["trace"] == "saved"
    ipopt, fatrop = rep["ipopt"]["after_dmps"], rep["fatrop"]["after_dmps"]
    assert not ipopt["feasible"] and all(s[0] == "Infeasible_Problem_Detected" for s in ipopt["starts"].values())
    assert fatrop["feasible"] and fatrop["fcl_clean"] and fatrop["starts"]["brake_after"][1:] == [True, 0.0]
    # Both solvers find the same MPC optimum there, and neither a continuation after the nominal action.
    assert rep["ipopt"]["mpc"]["objective"] == pytest.approx(rep["fatrop"]["mpc"]["objective"], abs=1e-6)
    assert not rep["ipopt"]["after_nominal"]["feasible"] and not rep["fatrop"]["after_nominal"]["feasible"]
