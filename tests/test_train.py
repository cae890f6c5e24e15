"""Training through the real CLI on tiny budgets: every variant saves, resumes and loads."""

import dataclasses
import json
import math
import os
from pathlib import Path

import pytest
import torch

from controllers.variants import VARIANTS
from dmps_verify import checkpoint
from dmps_verify.cli import main
from dmps_verify.policies import load_policy
from dmps_verify.train import TrainArgs, Trainer, episode_rates, new_episode_stats

TINY = ["--steps", "4800", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_train_save_resume_load(variant, tmp_path):
    out = tmp_path / variant
    assert main(["train", "--variant", variant, "--seed", "1", "--out", str(out), *TINY]) == 0
    info = json.loads((out / "final.json").read_text())["info"]
    assert info["iteration"] == 4 and info["agent_steps"] == 4800  # 4 x 4 scenarios x 12 steps x 25 slots
    # Resume with a larger budget: continues from iteration 4 rather than starting over.
    more = ["--steps", "7200", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1"]
    assert main(["train", "--variant", variant, "--seed", "1", "--out", str(out), "--resume", *more]) == 0
    info2 = json.loads((out / "final.json").read_text())["info"]
    assert info2["iteration"] == 6 and len(info2["history"]) == 6
    # Load into a fresh trainer: weights identical to the saved ones.
    tr = Trainer(TrainArgs(**info2["args"]))
    tr.restore("latest")
    assert tr.iteration == 6
    state, _ = checkpoint.load(out, "final")
    assert set(state) == {"agents"}  # the shipped file holds the networks only
    policy = load_policy(out)
    for name, tensor in tr.agents.state_dict().items():
        assert torch.equal(tensor, state["agents"][name])
        assert torch.equal(tensor, policy.agents.state_dict()[name])
    if variant.startswith("dmps"):
        assert "dmps/critic" in info2["history"][-1]


def test_training_without_a_terminal_prints_plain_progress_lines(tmp_path, capsys, monkeypatch):
    from dmps_verify import cli

    out = tmp_path / "run"
    assert main(["train", "--variant", "vanilla", "--seed", "1", "--out", str(out), *TINY]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("train vanilla s1: ")]
    assert len(lines) == 1 and "it 1 " in lines[0] and "1,200 / 4,800 agent-steps (25.0%)" in lines[0]
    assert "no episode ended yet" in lines[0]  # TINY's iterations end no episode
    monkeypatch.setattr(cli, "PROGRESS_LINE_S", 0.0)  # a line every iteration, resumed ones included
    more = ["--steps", "7200", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1", "--resume"]
    assert main(["train", "--variant", "vanilla", "--seed", "1", "--out", str(out), *more]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("train vanilla s1: ")]
    assert [ln.split()[4] for ln in lines] == ["5", "6"]


def test_progress_figures_carry_the_last_iteration_that_ended_episodes():
    from dmps_verify.cli import episode_figures

    nan = float("nan")
    rates = ("collision_rate", "success_rate", "v/success_rate", "r/success_rate")
    ended = {"iteration": 7, **dict(zip(rates, (4.0, 80.0, 70.0, 90.0), strict=True))}
    none = {"iteration": 8, **dict.fromkeys(rates, nan)}
    assert episode_figures(none, None) == "no episode ended yet"
    assert episode_figures(ended, ended) == "collision 4.0%  success 80.0% (vehicles 70.0%, robots 90.0%)"
    assert episode_figures(none, ended) == "collision 4.0%  success 80.0% (vehicles 70.0%, robots 90.0%) at it 7"


def test_truncated_or_tampered_checkpoint_is_refused(tmp_path):
    state = {"w": torch.arange(6.0).reshape(2, 3), "nested": {"k": [1, 2], "t": torch.ones(2)}}
    checkpoint.save(tmp_path, "c", state, {"note": "x"})
    back, info = checkpoint.load(tmp_path, "c")
    assert torch.equal(back["w"], state["w"]) and back["nested"]["k"] == [1, 2] and info == {"note": "x"}
    path = tmp_path / "c.safetensors"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(checkpoint.CheckpointError, match="SHA-256"):
        checkpoint.load(tmp_path, "c")
    flipped = bytearray(data)
    flipped[-1] ^= 0xFF
    path.write_bytes(bytes(flipped))
    with pytest.raises(checkpoint.CheckpointError, match="SHA-256"):
        checkpoint.load(tmp_path, "c")
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint"):
        checkpoint.load(tmp_path, "missing")


def test_the_verified_digest_is_the_recorded_one_and_names_a_campaigns_controller(tmp_path):
    import hashlib

    from dmps_verify.falsify import choose_controller
    from dmps_verify.policies import MODELS_DIR, shipped_seeds

    checkpoint.save(tmp_path, "c", {"w": torch.ones(3)}, {})
    _, _, digest = checkpoint.load_verified(tmp_path, "c")
    assert digest == hashlib.sha256((tmp_path / "c.safetensors").read_bytes()).hexdigest()
    assert digest == json.loads((tmp_path / "c.json").read_text())["sha256"]
    for name, folder in (
        ("dmps", shipped_seeds("dmps", MODELS_DIR)[0]),
        ("policy", shipped_seeds("rs", MODELS_DIR)[1]),
    ):
        recorded = json.loads((folder / "final.json").read_text())["sha256"]
        choice = choose_controller(name, str(folder) if name == "policy" else None)
        assert (
            choice.identity
            == f"{json.loads((folder / 'final.json').read_text())['info']['args']['variant']}:{recorded}"
        )
    assert choose_controller("scripted", None).identity == "scripted"


def test_bad_variant_exits_2(tmp_path):
    assert main(["train", "--variant", "bogus", "--out", str(tmp_path)]) == 2


def test_evaluate_writes_tables_and_plots(tmp_path, monkeypatch):
    models = tmp_path / "models"
    for variant, seeds in (("dmps", (0, 1)), ("dmps-no-grad", (0,))):
        for seed in seeds:
            out = models / variant / f"seed{seed}"
            assert main(["train", "--variant", variant, "--seed", str(seed), "--out", str(out), *TINY]) == 0
    res = tmp_path / "results"
    args = ["--episodes", "1", "--scenario", "light", "--variants", "dmps,dmps-no-grad", "--models", str(models)]
    assert main(["evaluate", *args, "--out", str(res)]) == 0
    t1 = json.loads((res / "table1.json").read_text())
    assert set(t1) == {"dmps", "dmps-no-grad"}
    for key in ("collision_rate", "vr_collision_rate", "success_rate", "avg_delay_s", "energy_kwh_per_100km"):
        entry = t1["dmps"][key]
        assert set(entry) == {"mean", "std", "per_seed"} and len(entry["per_seed"]) == 2
    assert t1["dmps"]["paper"]["collision_rate"] == 4.8
    # Each seed's rates with their counts and 95% intervals (DESIGN.md section 5), in the JSON and the table.
    counted = t1["dmps"]["per_seed_counts"]["seed1"]["collision_rate"]
    assert counted["value"] == pytest.approx(100 * counted["count"] / counted["of"])
    assert counted["ci95"][0] <= counted["value"] <= counted["ci95"][1]
    assert f"({counted['count']}/{counted['of']}; " in (res / "table1.md").read_text()
    assert "| dmps-no-grad | seed0 |" in (res / "table1.md").read_text()
    assert "timeout_rate" in t1["dmps"]["per_seed_counts"]["seed0"]
    assert "time out %" in (res / "table1.md").read_text()
    t2 = json.loads((res / "table2.json").read_text())
    assert set(t2) == {"dmps", "dmps-no-grad"}
    for fig in (
        "fig3_training.png",
        "fig4_collisions.png",
        "fig5_success_delay.png",
        "fig6_ablation.png",
        "energy_jerk.png",
    ):
        assert (res / fig).stat().st_size > 5_000
    assert main(["evaluate", "--variants", "am", "--models", str(models), "--out", str(res)]) == 2
    # A second run reuses each seed's cached metrics; --fresh re-runs them.
    assert (models / "dmps" / "seed1" / "eval_light_1.json").exists()
    import dmps_verify.evaluate as ev

    def no_rollouts(*a, **k):
        raise AssertionError("ran episodes despite the cache")

    monkeypatch.setattr(ev, "run_episodes", no_rollouts)
    assert main(["evaluate", *args, "--out", str(tmp_path / "again")]) == 0
    assert json.loads((tmp_path / "again" / "table1.json").read_text())["dmps"] == t1["dmps"]
    with pytest.raises(AssertionError, match="despite the cache"):
        main(["evaluate", *args, "--fresh", "--out", str(tmp_path / "fresh")])


def test_simulate_with_trained_policy_and_tampered_checkpoint(tmp_path):
    out = tmp_path / "m"
    assert main(["train", "--variant", "dmps", "--out", str(out), *TINY]) == 0
    sim_out = tmp_path / "sim"
    args = ["simulate", "--scenario", "light", "--episodes", "1", "--lidar-beams", "32"]
    assert main([*args, "--controller", "policy", "--checkpoint", str(out), "--out", str(sim_out)]) == 0
    assert (sim_out / "metrics.json").exists()
    st = out / "final.safetensors"
    st.write_bytes(st.read_bytes()[:-100])
    assert main([*args, "--controller", "policy", "--checkpoint", str(out), "--out", str(tmp_path / "x")]) == 2


def held_targets_by(setting: str, values: tuple, rollouts: int, draw_seed: int) -> dict:
    """``Trainer.held_targets`` of one rollout of a small dense DMPS run (after ``rollouts`` rollouts, into
    traffic) for each value of one ``TrainArgs`` setting, with the same random draws for each."""
    args = TrainArgs(variant="dmps", steps=10**6, num_envs=4, rollout_len=14, held_samples=96, seed=3)
    tr = Trainer(args)
    tr.reset_all()
    for _ in range(rollouts):
        roll = tr.rollout()
    out = {}
    for value in values:
        tr.args = dataclasses.replace(args, **{setting: value})
        tr.gen.manual_seed(draw_seed)
        out[value] = tr.held_targets(roll)
    return out


def test_closing_cost_counts_only_what_the_agent_moves_towards():
    """sim.safety's closing weights, and the held-action targets built with them: on the same
    samples never above the plain separation targets."""

    from sim.safety import closing_weights

    pos = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [-5.0, 0.0]]])
    vel = torch.tensor([[[2.0, 0.0], [0.0, 0.0], [1.0, 0.0]]])
    k = closing_weights(pos, vel, torch.tensor([1.0, 1.0, 2.0]))
    assert float(k[0, 0, 1]) == 1.0  # towards the one ahead at twice v_ref: clipped to 1
    assert float(k[0, 0, 2]) == 0.0  # away from the one behind
    assert float(k[0, 1, 0]) == 0.0 and float(k[0, 1, 2]) == 0.0  # standing still
    assert float(k[0, 2, 0]) == pytest.approx(0.5)  # the follower closes in at half its v_ref

    targets = held_targets_by("held_cost", ("all", "closing"), rollouts=4, draw_seed=11)
    obs, held, plain, valid = targets["all"]
    _, held_c, closing, valid_c = targets["closing"]
    assert torch.equal(held, held_c) and torch.equal(valid, valid_c)  # the same samples
    assert (closing <= plain + 1e-6).all()
    assert plain.max() > 0 and (closing < plain - 1e-6).any()


def test_timeout_rate_is_what_the_other_outcomes_leave_of_the_spawned_agents():
    from dmps_verify.evaluate import timeout_rate
    from sim.metrics import rate

    metrics = {
        "agents_spawned": 90,
        "success_rate": rate(60, 100),  # of every agent; the 10 that never entered are failures, not time-outs
        "collision_rate": rate(7, 90),
        "offroad_rate": rate(3, 90),
    }
    t = timeout_rate(metrics)
    assert (t["count"], t["of"]) == (20, 90)
    assert t["ci95"][0] < t["value"] < t["ci95"][1]
    with pytest.raises(ValueError, match="do not fit"):
        timeout_rate({**metrics, "success_rate": rate(85, 100)})


def test_timeout_rate_counts_the_agents_still_driving_when_the_episode_ends():
    from dmps_verify.evaluate import timeout_rate
    from dmps_verify.simulate import make_controller, run_episodes, scenarios_for
    from sim.config import SimConfig

    cfg = SimConfig(lidar_beams=0)
    res = run_episodes(scenarios_for("dense", 4, 3), make_controller("scripted", cfg), cfg)
    o = res.outcomes
    driving = o.spawned & ~o.finished & ~o.collided & ~o.offroad
    t = timeout_rate(res.metrics)
    assert t["count"] == int(driving.sum()) and t["of"] == int(o.spawned.sum())
    assert t["count"] > 0  # the scripted baseline leaves agents on the road in dense traffic


def test_the_delay_panel_names_each_methods_time_out_share(tmp_path, monkeypatch):
    """The delay counts only the agents that finish, so Fig. 5 says beside each bar how many did not; every bar
    shows its seeds' own figures as dots."""
    import matplotlib.collections
    import matplotlib.figure

    from dmps_verify.evaluate import METRIC_KEYS, write_plots

    def entry(mean):
        return {"mean": mean, "std": 0.5, "per_seed": [mean - 0.5, mean, mean + 0.5]}

    history = [[{"agent_steps": 0, "step_reward": 0.0}, {"agent_steps": 100, "step_reward": 1.0}]]
    results = {
        v: {**{k: entry(5.0) for k in METRIC_KEYS}, "timeout_rate": entry(share), "history": history}
        for v, share in (("vanilla", 2.3), ("rs", 4.1), ("am", 34.4), ("dmps", 8.5))
    }
    texts, dots = {}, {}
    save = matplotlib.figure.Figure.savefig

    def keep_texts(fig, path, *a, **k):
        texts[Path(path).name] = [t.get_text() for ax in fig.axes for t in [ax.title, *ax.texts]]
        dots[Path(path).name] = [
            len(c.get_offsets())
            for ax in fig.axes
            for c in ax.collections
            if isinstance(c, matplotlib.collections.PathCollection) and c.get_label() != "paper"
        ]
        return save(fig, path, *a, **k)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep_texts)
    write_plots(results, tmp_path)
    fig5 = texts["fig5_success_delay.png"]
    assert "delay s (agents that finished)" in fig5
    assert [t for t in fig5 if t.endswith("time out")] == ["2% time out", "4% time out", "34% time out", "8% time out"]
    assert not any(t.endswith("time out") for t in texts["fig4_collisions.png"])
    assert dots["fig5_success_delay.png"] == [3] * 8  # two panels of four methods, three seeds each


def test_paper_claims_are_decided_on_the_means():
    from dmps_verify.evaluate import METRIC_KEYS, paper_claims

    def row(col, suc, delay):
        vals = {"collision_rate": col, "success_rate": suc, "avg_delay_s": delay}
        return {k: {"mean": vals.get(k, 0.0)} for k in METRIC_KEYS}

    paper_like = {
        "vanilla": row(18.5, 25.4, 12.5),
        "rs": row(11.2, 52.3, 14.8),
        "am": row(7.1, 61.5, 18.2),
        "dmps": row(4.8, 81.6, 14.2),
        "dmps-no-pred": row(9.2, 51.6, 0.0),
        "dmps-no-grad": row(6.1, 68.4, 0.0),
    }
    assert all(c["holds"] for c in paper_claims(paper_like))
    worse = {**paper_like, "am": row(0.0, 44.3, 0.6), "dmps": row(7.6, 43.7, 2.2)}
    verdict = {c["claim"]: c["holds"] for c in paper_claims(worse)}
    assert verdict["DMPS-MAPPO has the lowest collision rate"] is False
    assert verdict["AM-MAPPO has the longest delay"] is False
    assert verdict["Vanilla MAPPO has the highest collision rate"] is True
    assert verdict["dmps-no-grad collides more than DMPS-MAPPO"] is False
    partial = paper_claims({"dmps": paper_like["dmps"]})
    assert [c["holds"] for c in partial[:4]] == [None] * 4 and partial[4]["holds"] is True
    assert all(c["evidence"] is None for c in partial)  # no per-seed values


def test_claims_carry_welch_tests_over_the_seeds_and_intervals_for_the_thresholds():
    from dmps_verify.evaluate import METRIC_KEYS, paper_claims, t_interval, welch_p

    # Welch's two-sided p for [1, 2, 3] against [4, 5, 6]: t = -3.674, 4 degrees of freedom (the incomplete beta
    # function, integrated numerically); the 95% t interval of [1, 2, 3]: 2 -+ 4.303 / sqrt(3).
    assert welch_p([1, 2, 3], [4, 5, 6]) == pytest.approx(0.0213116, abs=1e-6)
    assert t_interval([1, 2, 3]) == pytest.approx((2 - 2.48414, 2 + 2.48414), abs=1e-4)

    def row(col, suc, delay):
        vals = {"collision_rate": col, "success_rate": suc, "avg_delay_s": delay}
        return {
            k: {
                "mean": sum(vals.get(k, [0.0, 0.0])) / len(vals.get(k, [0.0, 0.0])),
                "per_seed": vals.get(k, [0.0, 0.0]),
            }
            for k in METRIC_KEYS
        }

    results = {
        "vanilla": row([20.0, 21.0, 22.0], [70.0, 71.0, 72.0], [4.0, 4.1, 4.2]),
        "rs": row([10.0, 11.0, 12.0], [75.0, 76.0, 77.0], [4.0, 4.1, 4.2]),
        "am": row([5.0, 6.0, 7.0], [60.0, 61.0, 62.0], [9.0, 9.1, 9.2]),
        "dmps": row([4.0, 6.0, 8.0], [80.0, 82.0, 84.0], [5.0, 5.1, 5.2]),
        "dmps-no-pred": row([4.0, 6.0, 8.0], [80.0, 81.0, 82.0], [5.0, 5.1, 5.2]),
        "dmps-no-grad": row([9.0, 10.0, float("nan")], [80.0, 81.0, 82.0], [5.0, 5.1, 5.2]),
    }
    ev = {c["claim"]: c["evidence"] for c in paper_claims(results)}
    lowest = ev["DMPS-MAPPO has the lowest collision rate"]
    assert (
        lowest["against"] == "am" and lowest["diff"] == pytest.approx(0.0) and lowest["welch_p"] == pytest.approx(1.0)
    )
    assert ev["DMPS-MAPPO has the highest success rate"]["against"] == "rs"
    assert ev["Vanilla MAPPO has the highest collision rate"]["welch_p"] < 1e-3  # 20-22 against 10-12
    assert ev["dmps-no-pred collides more than DMPS-MAPPO"]["welch_p"] == pytest.approx(1.0)
    # A seed that did not evaluate (nan) is left out of the test, not counted as zero.
    assert "over 2 and 3 seeds" in ev["dmps-no-grad collides more than DMPS-MAPPO"]["text"]
    lo, hi = ev["DMPS-MAPPO collisions <= 4.8%"]["ci95"]
    assert (lo, hi) == pytest.approx(t_interval([4.0, 6.0, 8.0])) and lo < 6.0 < hi


def test_team_credit_adds_the_mean_progress_of_the_agents_that_acted():
    from dmps_verify.train import team_credit

    reward = torch.tensor([[1.0, 2.0, 3.0]])
    progress = torch.tensor([[0.3, 0.1, 9.0]])
    acted = torch.tensor([[True, True, False]])
    out = team_credit(reward, progress, acted, 2.0)
    assert torch.allclose(out, torch.tensor([[1.4, 2.4, 3.0]]))
    per_slot = team_credit(reward, progress, acted, torch.tensor([0.0, 2.0, 2.0]))
    assert torch.allclose(per_slot, torch.tensor([[1.0, 2.4, 3.0]]))
    two = torch.tensor([[0.3, 0.1, 9.0], [0.5, 0.0, 0.0], [7.0, 7.0, 7.0]])
    seen = torch.tensor([[True, True, False], [True, False, False], [False, False, False]])
    centred = team_credit(torch.zeros(3, 3), two, seen, 1.0, centred=True)
    assert torch.allclose(centred, torch.tensor([[-0.15, -0.15, 0.0], [0.15, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    standing = torch.tensor([[0.3, 0.0, 9.0]])
    moving = team_credit(reward, standing, acted, 2.0, moving_only=True)
    assert torch.allclose(moving, torch.tensor([[1.3, 2.0, 3.0]]))


def test_team_credit_starts_at_its_share_of_the_budget():
    def rewards(**team):
        tr = Trainer(TrainArgs(variant="vanilla", steps=10_000, num_envs=2, rollout_len=8, seed=3, **team))
        tr.reset_all()
        before = torch.stack(tr.rollout().reward)
        tr.agent_steps = 6_000
        return tr, before, torch.stack(tr.rollout().reward)

    _, off_before, off_after = rewards()
    tr, team_before, team_after = rewards(team_progress=1.0, team_progress_from=0.5)
    assert torch.equal(team_before, off_before)
    assert not torch.allclose(team_after, off_after)
    assert torch.equal(tr.team_coef(), torch.ones(tr.env.n_slots))
    tr.agent_steps = 4_999
    assert tr.team_coef() is None
    with pytest.raises(ValueError, match="team_progress_from"):
        TrainArgs(team_progress_from=1.0)


def test_robots_alone_can_share_the_scenes_progress():
    tr = Trainer(TrainArgs(variant="vanilla", num_envs=2, team_progress=0.0, robot_team_progress=1.5))
    assert torch.equal(tr.team_coef(), torch.where(tr.env.is_vehicle, 0.0, 1.5))
    assert Trainer(TrainArgs(variant="vanilla", num_envs=2)).team_coef() is None
    with pytest.raises(ValueError, match="robot_team_progress"):
        TrainArgs(robot_team_progress=-1.0)


def test_curriculum_draws_lighter_traffic_first_then_the_training_density():
    from dmps_verify.train import curriculum_stages

    assert curriculum_stages("", "dense") == [("dense", 1.0)]
    stages = curriculum_stages("light:0.3, medium:0.2", "dense")
    assert [n for n, _ in stages] == ["light", "medium", "dense"]
    assert [e for _, e in stages] == pytest.approx([0.3, 0.5, 1.0])
    for bad in ("light", "foggy:0.2", "light:x", "light:0", "light:0.6,medium:0.4", "dense:0.2"):
        with pytest.raises(ValueError, match="curriculum"):
            TrainArgs(curriculum=bad, density="medium" if bad == "dense:0.2" else "dense")
    tr = Trainer(TrainArgs(variant="vanilla", steps=1000, num_envs=2, curriculum="light:0.5"))
    light = tr._scenario()
    tr.agent_steps = 600
    dense = tr._scenario()
    assert (len(light.vehicles), len(light.robots)) == (3, 4)
    assert (len(dense.vehicles), len(dense.robots)) == (10, 15)
    fresh = Trainer(TrainArgs(variant="vanilla", steps=1000, num_envs=2, curriculum="light:0.5"))
    fresh.reset_all()  # light scenarios on the dense slot layout: 7 of the 25 slots of each env used
    assert fresh.env.batch.present.sum(-1).tolist() == [7, 7]
    assert fresh.env.batch.present.shape == (2, 25)


def test_curriculum_mix_keeps_a_share_of_the_first_density_after_the_switch():
    from dmps_verify.train import mixed_in

    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="curriculum_mix"):
            TrainArgs(curriculum="light:0.4", curriculum_mix=bad)
    with pytest.raises(ValueError, match="curriculum_mix"):
        TrainArgs(curriculum="", curriculum_mix=0.2)
    draws = [mixed_in(i, 0.25) for i in range(4000)]
    assert 0.22 < sum(draws) / len(draws) < 0.28
    assert draws == [mixed_in(i, 0.25) for i in range(4000)]  # fixed by the index
    assert not any(mixed_in(i, 0.0) for i in range(200))

    def draw(tr, n):
        return [tr._scenario() for _ in range(n)]

    def size(s):
        return len(s.vehicles), len(s.robots)

    args = dict(variant="vanilla", steps=1000, num_envs=2, curriculum="light:0.5")
    plain, mixed = Trainer(TrainArgs(**args)), Trainer(TrainArgs(**args, curriculum_mix=0.3))
    early = draw(mixed, 20)
    assert early == draw(plain, 20) and {size(s) for s in early} == {(3, 4)}  # the light stage is unchanged
    plain.agent_steps = mixed.agent_steps = 600
    got, dense = draw(mixed, 200), draw(plain, 200)
    assert {size(s) for s in dense} == {(10, 15)}
    light = [size(g) == (3, 4) for g in got]
    assert 0.15 < sum(light) / len(light) < 0.45
    # every other scenario is the very dense one the plain run draws at that index
    assert all(g == d for g, d, lt in zip(got, dense, light, strict=True) if not lt)


def test_freeze_guard_falls_back_to_the_first_density_while_a_class_stands_and_survives_a_resume(tmp_path):
    from dmps_verify.train import freeze_fallback

    for bad in (dict(freeze_floor=60.0), dict(freeze_floor=-1.0), dict(freeze_floor=10.0, freeze_recover=101.0)):
        with pytest.raises(ValueError, match="freeze_floor"):
            TrainArgs(curriculum="light:0.4", **bad)
    with pytest.raises(ValueError, match="freeze_floor"):
        TrainArgs(curriculum="", freeze_floor=10.0)
    with pytest.raises(ValueError, match="freeze_window"):
        TrainArgs(freeze_window=0)

    def rows(*pairs):
        return [{"v/success_rate": v, "r/success_rate": r} for v, r in pairs]

    nan = math.nan
    guard = dict(floor=10.0, recover=50.0, window=2)
    assert not freeze_fallback(rows((80, 70), (60, 12)), False, **guard)  # robots' mean 41
    assert freeze_fallback(rows((80, 8), (60, 0)), False, **guard)  # robots' mean 4
    assert freeze_fallback(rows((2, 70), (nan, 80), (4, 90)), False, **guard)  # vehicles: NaN skipped, mean 3
    assert freeze_fallback(rows((80, 30), (60, 60)), True, **guard)  # robots at 45: still falling back
    assert not freeze_fallback(rows((80, 40), (60, 60)), True, **guard)  # both back at 50 or more
    assert not freeze_fallback(rows((0, 0)), False, 0.0, 50.0, 2)  # off
    assert freeze_fallback([], True, **guard)  # no row yet: the state stays

    def size(s):
        return len(s.vehicles), len(s.robots)

    args = TrainArgs(
        variant="vanilla",
        steps=1000,
        num_envs=2,
        curriculum="light:0.5",
        out=str(tmp_path),
        freeze_floor=10.0,
        freeze_window=2,
    )
    tr = Trainer(args)
    tr.agent_steps = 600
    tr.density_now()  # the final stage
    tr.history = [{"density": "light", "v/success_rate": 0.0, "r/success_rate": 0.0}]
    tr.update_guard()
    assert not tr.falling_back  # rows from the lighter stages do not count
    tr.history += [{"density": "dense", "v/success_rate": 70.0, "r/success_rate": r} for r in (5.0, 0.0)]
    tr.update_guard()
    assert tr.falling_back and {size(tr._scenario()) for _ in range(20)} == {(3, 4)}
    tr.save()
    resumed = Trainer(args)
    resumed.restore()
    assert resumed.falling_back and size(resumed._scenario()) == (3, 4)
    resumed.history += [{"density": "dense", "v/success_rate": 70.0, "r/success_rate": r} for r in (60.0, 55.0)]
    resumed.update_guard()
    assert not resumed.falling_back and {size(resumed._scenario()) for _ in range(20)} == {(10, 15)}
    # Off, the same rows change nothing.
    plain = Trainer(dataclasses.replace(args, freeze_floor=0.0))
    plain.agent_steps, plain.history = 600, tr.history
    plain.density_now()
    plain.update_guard()
    assert not plain.falling_back


def test_the_freeze_guard_runs_in_training_and_its_rows_say_when_it_fell_back(tmp_path, monkeypatch):
    import dmps_verify.train as train_mod

    real = train_mod.episode_rates
    # TINY's iterations end no episode; the robots are made to look frozen from the third one on.
    calls = iter(range(100))
    monkeypatch.setattr(
        train_mod,
        "episode_rates",
        lambda s: real(s) | {"v/success_rate": 80.0, "r/success_rate": 0.0 if next(calls) >= 2 else 90.0},
    )
    out = tmp_path / "g"
    guard = ["--set", "curriculum=light:0.25", "--set", "freeze_floor=10", "--set", "freeze_window=1"]
    assert main(["train", "--variant", "vanilla", "--seed", "1", "--out", str(out), *TINY, *guard]) == 0
    info = json.loads((out / "latest.json").read_text())["info"]
    flags = [row["fallback"] for row in info["history"]]
    # the switch comes after the first iteration; the third row turns the fallback on for the fourth
    assert [row["density"] for row in info["history"]][1:] == ["dense"] * 3
    assert flags == [False, False, False, True] and info["falling_back"]


def test_a_policy_trained_dense_acts_per_class_in_light_traffic(tmp_path):
    """The slot split comes from the batch, not from the training layout (10 vehicle slots)."""
    from dmps_verify.simulate import scenarios_for
    from sim.env import IntersectionEnv
    from sim.spaces import denormalize_action, slot_action_bounds

    out = tmp_path / "m"
    assert main(["train", "--variant", "vanilla", "--out", str(out), *TINY]) == 0
    pol = load_policy(out)
    assert pol.n_vehicles == 10
    scen = scenarios_for("light", 1, 3)
    env = IntersectionEnv(pol.cfg, len(scen[0].vehicles), len(scen[0].robots))
    obs = env.reset(scen)
    for _ in range(40):  # until agents have spawned and observe something
        obs = env.step(pol(env.batch, env.state, obs)).obs
    act = pol(env.batch, env.state, obs)
    want = pol.nominal(obs, 3)  # the light layout's 3 vehicle slots, not the training layout's 10
    low, high = slot_action_bounds(pol.cfg, env.batch.is_vehicle, obs.dtype)
    assert torch.allclose(act[..., 0], denormalize_action(want, low, high)[..., 0], atol=1e-6)


def test_resume_with_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    base = ["train", "--variant", "vanilla", "--seed", "1", "--out", str(out), *TINY]
    assert main(base) == 0
    assert main([*base, "--resume", "--set", "gamma=0.995"]) == 2
    assert "gamma: 0.99 -> 0.995" in capsys.readouterr().err
    longer = [a if a != "4800" else "9600" for a in base]
    assert main([*longer, "--resume"]) == 0  # a longer budget is a legitimate change
    assert json.loads((out / "final.json").read_text())["info"]["agent_steps"] >= 9600


def test_a_longer_budget_on_resume_does_not_go_back_to_lighter_traffic(tmp_path):
    args = TrainArgs(variant="vanilla", steps=1000, num_envs=2, curriculum="light:0.5", out=str(tmp_path))
    tr = Trainer(args)
    assert tr.density_now() == "light"
    tr.agent_steps = 600
    assert tr.density_now() == "dense"
    tr.save()
    longer = Trainer(dataclasses.replace(args, steps=2000))
    longer.restore()
    assert longer.agent_steps == 600 and longer.density_now() == "dense"  # 30% of the new budget
    assert Trainer(dataclasses.replace(args, steps=2000)).density_now() == "light"


def test_checkpoints_without_the_object_ranking_load_with_the_nearest_now(tmp_path):
    out = tmp_path / "m"
    assert main(["train", "--variant", "vanilla", "--out", str(out), *TINY]) == 0
    assert load_policy(out).cfg.object_ranking == "approach"  # the training default
    doc = json.loads((out / "final.json").read_text())
    del doc["info"]["args"]["object_ranking"]  # as written before the option existed
    (out / "final.json").write_text(json.dumps(doc))
    pol = load_policy(out)
    assert pol.args.object_ranking == "distance" and pol.cfg.object_ranking == "distance"


def test_dmps_horizon_sets_h_for_dmps_and_no_grad_but_not_the_no_pred_ablation(tmp_path):
    from dmps_verify.train import model_horizon

    assert model_horizon(TrainArgs(variant="dmps")) == 10  # unset: the paper's H
    assert model_horizon(TrainArgs(variant="dmps-no-grad", dmps_horizon=20)) == 20
    assert model_horizon(TrainArgs(variant="dmps-no-pred", dmps_horizon=20)) == 1
    with pytest.raises(ValueError, match="rollout_len must be >= 22"):
        TrainArgs(variant="dmps", dmps_horizon=20, rollout_len=12)
    with pytest.raises(ValueError, match="dmps_horizon"):
        TrainArgs(variant="dmps", dmps_horizon=0)
    out = tmp_path / "h4"
    assert main(["train", "--variant", "dmps", "--out", str(out), *TINY, "--set", "dmps_horizon=4"]) == 0
    pol = load_policy(out)
    assert pol.agents.dmps.cfg.horizon == 4
    obs = torch.zeros(3, pol.agents.dmps.cfg.obs_dim)
    assert pol.agents.dmps.step_costs(obs, torch.zeros(3, 2)).shape == (3, 4)
    doc = json.loads((out / "final.json").read_text())
    del doc["info"]["args"]["dmps_horizon"]  # as written before the option existed
    (out / "final.json").write_text(json.dumps(doc))
    assert load_policy(out).agents.dmps.cfg.horizon == 10  # H has no weights of its own


def test_actor_safety_term_robot_horizon_and_tolerance(monkeypatch):
    from controllers.dmps import DMPSModel

    with pytest.raises(ValueError, match="robot_safety_horizon"):
        TrainArgs(variant="dmps", robot_safety_horizon=0)
    with pytest.raises(ValueError, match="safety_tolerance"):
        TrainArgs(variant="dmps", safety_tolerance=-0.1)
    calls = []
    original = DMPSModel.trajectory_cost

    def spy(self, obs, action, horizon=None):
        calls.append((action.shape[-1], horizon))
        return original(self, obs, action, horizon)

    args = TrainArgs(variant="dmps", num_envs=4, rollout_len=24, dmps_horizon=8, robot_safety_horizon=3)
    tr = Trainer(dataclasses.replace(args, safety_tolerance=1e3))  # above any C: nothing penalised
    tr.reset_all()
    tr.update(tr.rollout())  # iteration 0 has no actor term (the model is untrained)
    tr.iteration = 1
    monkeypatch.setattr(DMPSModel, "trajectory_cost", spy)
    stats = tr.update(tr.rollout())
    # PPO passes call it once per class and minibatch; the robots' call asks for 3 of the 8 steps.
    assert tr.horizon == 8 and calls
    n_min = tr.args.epochs * tr.args.minibatches
    assert calls.count((2, 3)) == n_min and calls.count((2, None)) == n_min
    assert stats["r/predicted_cost"] > 0 and stats["v/predicted_cost"] > 0
    assert stats["r/penalised_cost"] == 0 and stats["v/penalised_cost"] == 0


def test_am_starts_from_the_continuous_actors_initial_gaussians_not_a_brake():
    from controllers.action_mask import VEHICLE_ACCELS, VEHICLE_STEERS, robot_actions, vehicle_actions
    from dmps_verify.train import Agents

    obs = torch.randn(64, 118)

    def mean_command(init):
        agents = Agents(TrainArgs(variant="am", discrete_init=init), 118, 25, True, 10)
        with torch.no_grad():
            pv = torch.softmax(agents.actor_v.net(obs), -1)
            pr = torch.softmax(agents.actor_r.net(obs), -1)
        return pv @ vehicle_actions(), pv.reshape(64, len(VEHICLE_ACCELS), -1).sum(1), pr @ robot_actions()

    v, steer, r = mean_command("gaussian")
    assert v[:, 0].abs().max() < 0.3  # coasting, as GaussianActor starts (m/s^2)
    assert (steer.argmax(-1) == VEHICLE_STEERS.index(0.0)).all()  # straight is the likeliest steering
    assert (steer[:, 0] < steer[:, 1]).all()  # and the widest angles the least likely
    assert r[:, 0].abs().max() < 0.05
    v_uniform, _, _ = mean_command("uniform")
    assert torch.allclose(v_uniform[:, 0], torch.tensor(-19.0 / 12.0), atol=0.05)  # the mean of the six accels
    with pytest.raises(ValueError, match="discrete_init"):
        TrainArgs(variant="am", discrete_init="zeros")


def test_fingerprint_ignores_prose_but_not_code():
    from dmps_verify.evaluate import source_digest

    base = 'def f(x):\n    """Doubles."""\n    return 2 * x  # twice\n'
    same = 'def f(x):\n    """Twice x,\n    reworded."""\n\n    return 2 * x\n'
    assert source_digest(base) == source_digest(same)
    assert source_digest(base) != source_digest(base.replace("2 * x", "3 * x"))
    assert source_digest(base) != source_digest(base.replace("(x)", "(x, y=1)"))
    # A string that is not a docstring is code.
    assert source_digest('x = 1\n"a"\n') != source_digest('x = 1\n"b"\n')
    assert source_digest('"""Module doc."""\nx = 1\n') == source_digest("x = 1\n")


LOADED = """
import json, sys
from dmps_verify.simulate import make_controller, run_episodes, scenarios_for
from sim.config import SimConfig
for name in ("dmps", "am", "cbf"):
    ctrl = make_controller(name, SimConfig())
    run_episodes(scenarios_for("light", 1, 0), ctrl, getattr(ctrl, "cfg", SimConfig()), batch_size=1)
print(json.dumps([m.__file__ for m in list(sys.modules.values()) if getattr(m, "__file__", None)]))
"""


def test_the_evaluation_fingerprint_covers_every_project_module_an_evaluation_loads(tmp_path):
    import subprocess
    import sys

    from dmps_verify.evaluate import PROJECT_PACKAGES, ROOT, evaluation_sources, import_closure
    from dmps_verify.falsify import campaign_sources

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", LOADED], capture_output=True, text=True, cwd=ROOT, env=env)
    assert done.returncode == 0, done.stderr
    loaded = {Path(f).resolve() for f in json.loads(done.stdout.splitlines()[-1])}
    project = {f for f in loaded if f.is_relative_to(ROOT) and f.relative_to(ROOT).parts[0] in PROJECT_PACKAGES}
    covered = set(evaluation_sources())
    assert project <= covered, sorted(str(f) for f in project - covered)
    assert ROOT / "dmps_verify" / "train.py" in covered  # the policies' action rules live there
    assert ROOT / "controllers" / "nmpc.py" not in covered  # the NMPC never runs in an evaluation
    assert ROOT / "controllers" / "nmpc.py" in campaign_sources()  # ... but the divergence objective's does
    bad = tmp_path / "rel.py"
    bad.write_text("def f():\n    from . import x\n")
    with pytest.raises(ValueError, match="relative import"):
        import_closure([bad])


def test_held_action_replay_keeps_the_newest_states_and_survives_a_resume(tmp_path):
    out = tmp_path / "replay"
    replay = ["--set", "held_buffer=150", "--set", "held_samples=64", "--set", "held_batch=100"]
    args = ["train", "--variant", "dmps", "--seed", "2", "--out", str(out), "--set", "dmps_horizon=4", *replay]
    assert main([*args, *TINY]) == 0
    history = json.loads((out / "final.json").read_text())["info"]["history"]
    fresh = [row["dmps/held_states"] for row in history]
    assert all(n <= 64 for n in fresh) and sum(fresh) > 150
    cumulative = torch.tensor(fresh).cumsum(0).clamp_max(150).tolist()
    assert [row["dmps/held_replay"] for row in history] == cumulative  # first in, first out, capped
    tr = Trainer(TrainArgs(**json.loads((out / "latest.json").read_text())["info"]["args"]))
    tr.restore()
    obs, held, target, valid = tr.held_replay
    assert len(obs) == len(held) == len(target) == len(valid) == 150 and valid.dtype == torch.bool
    assert target.shape[1:] == (4, 4) and target[valid].min() >= 0
    # The newest states sit at the end: one more iteration drops the oldest and keeps the rest.
    tr.reset_all()
    stats = tr.update(tr.rollout())
    n = stats["dmps/held_states"]
    assert 0 < n <= 64 and torch.equal(tr.held_replay[0][: 150 - n], obs[n:])
    with pytest.raises(ValueError, match="held_buffer"):
        TrainArgs(variant="dmps", held_buffer=-1)


def test_road_edge_term_charges_a_vehicle_that_steers_off_the_road_and_nothing_in_its_lane():
    from dmps_verify.train import held_action_costs, road_edge_cost

    half = torch.tensor([[2.35, 0.95]])
    at = lambda y, h=0.0: float(road_edge_cost(torch.tensor([[0.0, y]]), torch.tensor([h]), half, 1.0, 0.5)[0])  # noqa: E731
    assert at(5.25) == 0.0 and at(-5.25) == 0.0  # centred in an outer lane: 0.8 m to the edge
    assert 0.0 < at(5.6) < at(5.85) < 1.0 < at(6.1)  # 0.45, 0.2, -0.05 m: the last is off the road
    assert at(5.25, 0.2) > 0.0  # turned towards the edge, the front corner is near it

    # Held actions of a vehicle eastbound in the outer lane (y = -5.25), alone: straight on costs
    # nothing; steering right, towards the edge at y = -7, costs once it nears the edge.
    tr = Trainer(TrainArgs(variant="dmps", steps=1000, num_envs=1))
    tr.reset_all()  # slot 0 is a vehicle
    n = tr.env.n_slots
    zero = torch.zeros(1)
    ego = {
        "pos": torch.tensor([[0.0, -5.25]]),
        "heading": zero,
        "speed": torch.tensor([10.0]),
        "s": zero,
        "entry": torch.zeros(1, 2),
        "route_heading": zero,
    }
    steer = tr.cfg.vehicle.steer_max_rad
    phys = torch.tensor([[[0.0, 0.0], [0.0, -steer]]])

    def nobody(k: int):  # no other agent present at any step
        return (
            torch.zeros(1, n, 2),
            torch.zeros(1, n),
            torch.zeros(1, n, dtype=torch.bool),
            torch.ones(1, dtype=torch.bool),
        )

    costs = {
        w: held_action_costs(tr.cfg, tr.env.batch, torch.tensor([0]), ego, phys, nobody, 10, road_cost=w)
        for w in (0.0, 1.0)
    }
    assert float(costs[0.0][0].abs().max()) == 0.0  # the simulator's cost counts other agents only
    target, valid = costs[1.0]
    assert valid.all() and float(target[0, 0].max()) == 0.0
    assert float(target[0, 1, 0]) < float(target[0, 1, -1]) and float(target[0, 1].max()) > 1.0  # off the road


def test_held_steering_executed_varies_only_the_acceleration_between_held_actions():
    held = held_targets_by("held_steering", ("random", "executed"), rollouts=3, draw_seed=5)
    rnd, exe = held["random"][1], held["executed"][1]  # held actions (S, K, 2)
    assert torch.equal(rnd[..., 0], exe[..., 0]) and torch.equal(rnd[:, 0], exe[:, 0])  # same draws, same executed
    assert (exe[..., 1] == exe[:, :1, 1]).all()  # one steering per state: the executed one
    assert (rnd[..., 1] != rnd[:, :1, 1]).any()
    with pytest.raises(ValueError, match="held_steering"):
        TrainArgs(variant="dmps", held_steering="zero")


def test_effective_action_moves_the_agent_exactly_as_the_command_it_replaces():
    from dmps_verify.train import effective_action
    from sim.config import SimConfig
    from sim.dynamics import path_step, vehicle_step
    from sim.spaces import denormalize_action, slot_action_bounds

    cfg = SimConfig()
    is_vehicle = torch.tensor([True, True, True, False, False])
    low, high = slot_action_bounds(cfg, is_vehicle)
    vmax = torch.where(is_vehicle, cfg.vehicle.speed_max_mps, cfg.robot.speed_max_mps)
    speed = torch.stack((vmax[0], vmax[0] - 0.05, torch.tensor(0.0), vmax[3], torch.tensor(0.0)))
    a = torch.tensor([[1.0, 0.3], [1.0, -0.2], [-1.0, 0.0], [0.8, 0.0], [-0.7, 0.0]])
    eff = effective_action(a, low, high, speed, vmax, cfg.dt_s)
    accel = denormalize_action(eff, low, high)[:, 0]
    # At top speed or standing still: zero acceleration; 0.05 m/s under top speed: 0.5 m/s^2 (dt 0.1 s).
    assert torch.allclose(accel, torch.tensor([0.0, 0.05 / cfg.dt_s, 0.0, 0.0, 0.0]), atol=1e-5)
    assert torch.allclose(eff[:, 1], a[:, 1], atol=1e-6)  # the steering is left alone

    def held(action, steps=20):  # the motion with the action held, as the held-action targets roll it out
        phys = denormalize_action(action, low, high)
        pos, hd, v, s = torch.zeros(5, 2), torch.zeros(5), speed.clone(), torch.zeros(5)
        out = []
        for _ in range(steps):
            vc = cfg.vehicle
            pos, hd, vv = vehicle_step(pos, hd, v, phys[:, 0], phys[:, 1], vc.wheelbase_m, vc.speed_max_mps, cfg.dt_s)
            s, vr = path_step(s, v, phys[:, 0], cfg.robot.speed_max_mps, cfg.dt_s)
            v = torch.where(is_vehicle, vv, vr)
            moved = torch.where(is_vehicle[:, None], torch.cat((pos, hd[:, None]), -1), 0.0)  # robots: s only
            out.append(torch.cat((moved, v[:, None], torch.where(is_vehicle, 0.0, s)[:, None]), -1))
        return torch.stack(out)

    assert torch.allclose(held(eff), held(a), atol=1e-5)
    inside = torch.tensor([[0.2, 0.1], [-0.3, 0.0], [0.5, 0.0], [-0.2, 0.0], [0.4, 0.0]])
    mid = torch.stack((0.5 * vmax[0], 0.5 * vmax[0], 0.5 * vmax[0], 0.5 * vmax[3], 0.5 * vmax[3]))
    assert torch.allclose(effective_action(inside, low, high, mid, vmax, cfg.dt_s), inside, atol=1e-6)


def test_effective_mean_judges_the_clipped_mean_and_passes_its_gradient_through(monkeypatch):
    from torch import nn

    from controllers.dmps import DMPSModel
    from sim.spaces import PROPRIO_FEATURES, normalize_action

    seen = []
    original = DMPSModel.trajectory_cost

    def spy(self, obs, action, horizon=None):
        seen.append(action.detach().clone())
        return original(self, obs, action, horizon)

    class Fixed(nn.Module):  # an actor whose mean is one parameter per observation
        def __init__(self):
            super().__init__()
            self.p = nn.Parameter(torch.tensor([[1.0, 0.2], [1.0, 0.2], [-1.0, 0.0]]))

        def mean(self, obs):
            return self.p

    monkeypatch.setattr(DMPSModel, "trajectory_cost", spy)
    for effective in (False, True):
        tr = Trainer(TrainArgs(variant="dmps", num_envs=2, rollout_len=12, dmps_horizon=4, effective_mean=effective))
        obs = torch.zeros(3, tr.env.obs_dim)
        obs[:, PROPRIO_FEATURES.index("speed_frac")] = torch.tensor([1.0, 0.5, 0.0])  # top speed, half, standing
        actor = Fixed()
        tr.actor_safety_term("v", actor, obs, {}).backward()
        a = seen[-1]
        if not effective:
            assert torch.equal(a, actor.p.detach())
            continue
        zero = normalize_action(torch.zeros(2), tr.low[0], tr.high[0])[0]  # 0 m/s^2 in normalised units
        # At top speed and at standstill the dynamics can do 0 m/s^2 at most / least; at half speed, anything.
        assert torch.allclose(a[:, 0], torch.stack((zero, torch.tensor(1.0), zero)), atol=1e-5)
        assert torch.allclose(a[:, 1], actor.p.detach()[:, 1])  # the steering is left alone
        assert actor.p.grad is not None and actor.p.grad[0].abs().sum() > 0  # straight through the clip


def test_step_per_component_scales_the_correction_and_leaves_masked_steering_alone():
    from controllers.dmps import correct

    with pytest.raises(ValueError, match="robot_step"):
        TrainArgs(variant="dmps", robot_step=-1.0)
    args = dict(variant="dmps", num_envs=2, rollout_len=12, dmps_horizon=4)
    plain = Trainer(TrainArgs(**args))
    tr = Trainer(TrainArgs(**args, vehicle_steer_step=0.0, robot_step=2.0))
    nv = tr.nv
    assert torch.equal(tr.mask[:nv], torch.tensor([[1.0, 0.0]]).expand(nv, 2))
    assert torch.equal(tr.mask[nv:], torch.tensor([[2.0, 0.0]]).expand(tr.mask.shape[0] - nv, 2))
    tr.agents.dmps.load_state_dict(plain.agents.dmps.state_dict())
    plain.reset_all()
    obs = plain.obs
    a = torch.zeros(obs.shape[0], obs.shape[1], 2)
    base = correct(plain.agents.dmps, obs, a, plain.mask)
    scaled = correct(tr.agents.dmps, obs, a, tr.mask)
    step0, step1 = base.corrected - a, scaled.corrected - a
    assert torch.equal(step1[:, :nv, 1], torch.zeros_like(step1[:, :nv, 1]))  # vehicles: steering untouched
    assert torch.allclose(step1[:, :nv, 0], step0[:, :nv, 0], atol=1e-6)  # vehicles: the same braking step
    # Robots: twice the step wherever neither is clipped at the bounds.
    free = (base.corrected[:, nv:, 0].abs() < 0.45) & (step0[:, nv:, 0].abs() > 1e-6)
    assert free.any()
    assert torch.allclose(step1[:, nv:, 0][free], 2 * step0[:, nv:, 0][free], atol=1e-5)


def test_effective_bound_penalises_only_means_beyond_what_the_dynamics_can_do():
    from sim.spaces import PROPRIO_FEATURES, normalize_action

    with pytest.raises(ValueError, match="effective_bound_coef"):
        TrainArgs(variant="vanilla", effective_bound_coef=-0.1)
    tr = Trainer(TrainArgs(variant="vanilla", num_envs=2, rollout_len=8, effective_bound_coef=1.0))
    zero_v = float(normalize_action(torch.zeros(2), tr.low[0], tr.high[0])[0])  # 0 m/s^2, normalised
    obs = torch.zeros(4, tr.env.obs_dim)
    obs[:, PROPRIO_FEATURES.index("speed_frac")] = torch.tensor([0.0, 0.0, 1.0, 0.5])
    # standing and braking (beyond), standing and starting (inside), at top speed and speeding up (beyond),
    # at half speed with a full brake (7 m/s is above what -8 m/s^2 removes in 0.1 s: inside)
    mean = torch.tensor([zero_v - 0.4, zero_v + 0.2, zero_v + 0.3, -1.0], requires_grad=True)
    beyond = tr.beyond_effective("v", obs, mean)
    assert beyond.item() == pytest.approx((0.4**2 + 0.3**2) / 4, rel=1e-5)
    beyond.backward()
    assert mean.grad[0] < 0 and mean.grad[2] > 0  # pulled back to the edge from both sides
    assert mean.grad[1] == 0 and mean.grad[3] == 0
    # Robots: the same at their own bounds (-1..1 m/s^2, so 0 m/s^2 is the middle of the range).
    rslot = tr.nv
    assert float(normalize_action(torch.zeros(2), tr.low[rslot], tr.high[rslot])[0]) == pytest.approx(0.0)
    assert tr.beyond_effective("r", obs[:2], torch.tensor([-0.5, 0.5])).item() == pytest.approx(0.25 / 2)
    # The option reaches the loss: one update runs and logs the term for both classes.
    tr.reset_all()
    stats = tr.update(tr.rollout())
    assert "v/mean_beyond_effective" in stats and "r/mean_beyond_effective" in stats
    with pytest.raises(ValueError, match="robot_effective_bound_coef"):
        TrainArgs(variant="vanilla", robot_effective_bound_coef=-1.0)
    tr = Trainer(
        TrainArgs(
            variant="vanilla", num_envs=2, rollout_len=8, effective_bound_coef=1.0, robot_effective_bound_coef=0.0
        )
    )
    tr.reset_all()
    stats = tr.update(tr.rollout())
    assert "v/mean_beyond_effective" in stats and "r/mean_beyond_effective" not in stats  # vehicles only


def test_robot_gamma_discounts_the_robots_only():
    for bad in (1.5, 0.0):
        with pytest.raises(ValueError, match="robot_gamma"):
            TrainArgs(variant="vanilla", robot_gamma=bad)
    tr = Trainer(TrainArgs(variant="vanilla", num_envs=2, rollout_len=16))
    tr.reset_all()
    r = tr.rollout()
    adv0, ret0, acted = tr.gae(r)
    tr.gamma = torch.where(tr.env.is_vehicle, tr.args.gamma, 0.5)  # what robot_gamma=0.5 sets
    adv1, ret1, _ = tr.gae(r)
    nv = tr.nv
    assert torch.equal(adv0[..., :nv], adv1[..., :nv])
    assert not torch.allclose(adv0[..., nv:][acted[..., nv:]], adv1[..., nv:][acted[..., nv:]])
    assert torch.equal(Trainer(TrainArgs(variant="vanilla", num_envs=2, robot_gamma=0.5)).gamma, tr.gamma)


def test_the_clock_and_the_timeout_penalty_reach_the_simulator_and_the_loaded_policy(tmp_path):
    from controllers.variants import variant_spec

    cfg = TrainArgs(variant="rs", clock=True, timeout_penalty=2.0).sim_config(variant_spec("rs"))
    assert cfg.clock_feature and cfg.reward.timeout == 2.0
    assert cfg.reward.proximity == variant_spec("rs").reward.proximity  # rs keeps its own shaping
    out = tmp_path / "m"
    assert main(["train", "--variant", "vanilla", "--out", str(out), *TINY, "--set", "clock=true"]) == 0
    pol = load_policy(out)
    assert pol.cfg.clock_feature and pol.cfg.reward.timeout == 0.0
    doc = json.loads((out / "final.json").read_text())
    assert doc["info"]["obs_dim"] == Trainer(TrainArgs(variant="vanilla", num_envs=2)).env.obs_dim + 1


@pytest.mark.parametrize("effective", [False, True])
def test_a_policy_trained_on_effective_commands_is_evaluated_on_them(tmp_path, monkeypatch, effective):
    from dmps_verify.compare import record_episode
    from sim.env import IntersectionEnv
    from sim.scenario import generate
    from sim.spaces import denormalize_action, slot_action_bounds

    out = tmp_path / "m"
    flag = f"effective_nominal={effective}"
    assert main(["train", "--variant", "dmps", "--out", str(out), *TINY, "--set", flag]) == 0
    pol = load_policy(out)
    env = IntersectionEnv(pol.cfg, 10, 15)
    obs = env.reset([generate("dense", 3)])
    for _ in range(40):  # until some agents are on their way
        obs = env.step(pol(env.batch, env.state, obs)).obs
    st, on = env.state, env.state.active[0]
    assert on.any()
    braking = torch.zeros(1, 25, 2)
    braking[..., 0] = -1.0  # full braking: at standstill (forced below) it moves nobody
    monkeypatch.setattr(type(pol), "nominal", lambda self, o, n_vehicles=None: braking.clone())
    st.speed_mps[0, :] = 0.0
    got = pol.executed_nominal(env.batch, st, obs)
    low, high = slot_action_bounds(pol.cfg, env.batch.is_vehicle)
    accel = denormalize_action(got, low, high)[0, :, 0]
    if effective:  # clipped to 0 m/s^2 for the active agents, as in training; the waiting ones keep theirs
        assert torch.allclose(accel[on], torch.zeros(int(on.sum())), atol=1e-5)
        assert torch.equal(got[0, ~on], braking[0, ~on])
    else:
        assert torch.equal(got, braking)
    # The comparison records what the safety layer receives.
    monkeypatch.undo()
    seen = []
    real = type(pol).executed_nominal
    monkeypatch.setattr(type(pol), "executed_nominal", lambda self, *a: seen.append(real(self, *a)) or seen[-1])
    rec = record_episode(generate("light", 0), pol)
    assert len(rec.nominal) == len(seen[::2]) > 1
    assert all(torch.equal(r, s[0]) for r, s in zip(rec.nominal, seen[::2], strict=True))


def test_a_policy_is_evaluated_with_the_step_per_component_it_trained_with(tmp_path):
    """``TrainArgs.vehicle_steer_step`` and ``robot_step`` scale the correction at evaluation as in
    training (``LoadedPolicy.correction_mask``), not only in the trainer."""
    from controllers.dmps import correct
    from sim.env import IntersectionEnv
    from sim.scenario import generate
    from sim.spaces import slot_action_bounds

    out = tmp_path / "m"
    steps = ["--set", "vehicle_steer_step=0.0", "--set", "robot_step=2.0"]
    assert main(["train", "--variant", "dmps", "--out", str(out), *TINY, *steps]) == 0
    pol = load_policy(out)
    assert (pol.args.vehicle_steer_step, pol.args.robot_step) == (0.0, 2.0)
    env = IntersectionEnv(pol.cfg, 10, 15)
    obs = env.reset([generate("dense", 3)])
    for _ in range(40):  # until some agents of both classes are on their way
        obs = env.step(pol(env.batch, env.state, obs)).obs
    on, iv = env.state.active[0], env.batch.is_vehicle
    assert (on & iv).any() and (on & ~iv).any()
    pol(env.batch, env.state, obs)
    res = pol.last_correction
    low, high = slot_action_bounds(pol.cfg, iv)
    plain = correct(pol.agents.dmps, obs, pol.executed_nominal(env.batch, env.state, obs), (high > low).float())
    assert torch.equal(res.nominal, plain.nominal)
    # The vehicles' steering is never moved; the robots' acceleration steps twice as far.
    assert torch.equal(res.grad[0, iv, 1], torch.zeros(int(iv.sum())))
    assert torch.equal(res.corrected[0, iv, 1], res.nominal[0, iv, 1])
    torch.testing.assert_close(res.grad[0, ~iv, 0], 2.0 * plain.grad[0, ~iv, 0])
    torch.testing.assert_close(res.grad[0, iv, 0], plain.grad[0, iv, 0])
    assert plain.grad[0, ~iv, 0].abs().max() > 0 and plain.grad[0, iv, 1].abs().max() > 0


def test_episode_log_counts_each_class_apart():
    """A class that stands while the other drives shows in the per-class success of the history."""
    from sim.state import ACTIVE, COLLIDED, FINISHED

    tr = Trainer(TrainArgs(variant="vanilla", num_envs=2, rollout_len=4))
    tr.reset_all()
    st, nv = tr.env.state, tr.nv
    spawned = tr.env.batch.present[0].clone()
    st.spawn_step[0, spawned] = 0  # as if every agent of the scenario had entered
    v_slots = spawned[:nv].nonzero().flatten()
    r_slots = spawned[nv:].nonzero().flatten() + nv
    assert len(v_slots) >= 2 and len(r_slots) >= 1
    st.status[0, spawned] = FINISHED  # every robot and all vehicles but two finish
    st.status[0, v_slots[0]] = ACTIVE  # timed out
    st.status[0, v_slots[1]] = COLLIDED
    tr._log_episode(0)
    s = tr.episode_stats
    assert (s["v_agents"], s["v_finished"]) == (len(v_slots), len(v_slots) - 2)
    assert (s["r_agents"], s["r_finished"]) == (len(r_slots), len(r_slots))
    assert s["collided"] == 1
    rates = episode_rates(s)
    n = len(v_slots) + len(r_slots)
    assert rates["episode_agents"] == n
    assert rates["success_rate"] == pytest.approx(100.0 * (n - 2) / n)
    assert rates["collision_rate"] == pytest.approx(100.0 / n)
    assert rates["v/success_rate"] == pytest.approx(100.0 * (len(v_slots) - 2) / len(v_slots))
    assert rates["r/success_rate"] == 100.0
    assert all(math.isnan(v) for k, v in episode_rates(new_episode_stats()).items() if k != "episode_agents")


def test_history_rows_carry_the_per_class_success_and_old_checkpoints_resume(tmp_path):
    out = tmp_path / "run"
    assert main(["train", "--variant", "vanilla", "--seed", "1", "--out", str(out), *TINY]) == 0
    row = json.loads((out / "final.json").read_text())["info"]["history"][-1]
    assert {"v/success_rate", "r/success_rate"} <= set(row)
    # A checkpoint written before the per-class counters (totals only) still resumes.
    latest = out / "latest.json"
    doc = json.loads(latest.read_text())
    doc["info"]["episode_stats"] = {"agents": 0, "collided": 0, "finished": 0, "return_sum": 0.0}
    latest.write_text(json.dumps(doc))
    more = ["--steps", "7200", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1"]
    assert main(["train", "--variant", "vanilla", "--seed", "1", "--out", str(out), "--resume", *more]) == 0
    assert json.loads((out / "final.json").read_text())["info"]["iteration"] == 6


def test_linear_lr_decay_follows_the_agent_steps_and_reaches_the_optimiser(tmp_path):
    args = TrainArgs(variant="vanilla", steps=1000, num_envs=2, lr=3e-4, lr_final=0.0, out=str(tmp_path / "d"))
    tr = Trainer(args)
    for done, want in ((0, 3e-4), (250, 2.25e-4), (1000, 0.0), (1500, 0.0)):
        assert tr.lr_now(done) == pytest.approx(want, abs=1e-12)
    assert Trainer(dataclasses.replace(args, lr_final=None)).lr_now(500) == 3e-4
    with pytest.raises(ValueError, match="lr_final"):
        TrainArgs(variant="vanilla", lr=3e-4, lr_final=1e-3)
    out = tmp_path / "m"
    assert main(["train", "--variant", "vanilla", "--out", str(out), *TINY, "--set", "lr_final=0"]) == 0
    info = json.loads((out / "final.json").read_text())["info"]
    rows, steps = info["history"], info["args"]["steps"]
    lrs = [row["lr"] for row in rows]
    assert lrs[0] == pytest.approx(3e-4) and all(b < a for a, b in zip(lrs, lrs[1:], strict=False))
    # each update runs at the rate of the agent-steps done before its rollout
    before = [0] + [row["agent_steps"] for row in rows[:-1]]
    assert lrs == pytest.approx([3e-4 * (1 - min(d / steps, 1.0)) for d in before])


def test_weight_averaging_ships_the_mean_of_the_iterates_and_survives_a_resume(tmp_path):
    args = TrainArgs(variant="dmps", steps=4800, num_envs=4, rollout_len=24, average_from=0.5, out=str(tmp_path / "d"))
    tr = Trainer(args)
    tr.reset_all()
    iterates = []
    while tr.agent_steps < args.steps:
        tr.update(tr.rollout())
        tr.accumulate_average()
        if tr.agent_steps >= 0.5 * args.steps:
            iterates.append({k: v.clone() for k, v in tr.agents.state_dict().items()})
    assert tr.averaged == len(iterates) >= 2
    for k, v in tr.average.items():
        if v.is_floating_point():
            torch.testing.assert_close(v, torch.stack([it[k] for it in iterates]).mean(0), rtol=1e-5, atol=1e-6)
    moved = [k for k in tr.average if not torch.equal(tr.average[k], iterates[-1][k])]
    assert any(k.startswith("actor_v.") for k in moved) and any(k.startswith("dmps.") for k in moved)
    with pytest.raises(ValueError, match="average_from"):
        TrainArgs(variant="vanilla", average_from=1.0)

    # through the CLI, stopped half-way and resumed: final holds the mean, last the raw weights
    out = tmp_path / "m"
    half = ["--steps", "2400", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1"]
    assert main(["train", "--variant", "vanilla", "--out", str(out), *half, "--set", "average_from=0.25"]) == 0
    first = json.loads((out / "final.json").read_text())["info"]["averaged"]
    resumed = ["train", "--variant", "vanilla", "--out", str(out), *TINY, "--resume", "--set", "average_from=0.25"]
    assert main(resumed) == 0
    info = json.loads((out / "final.json").read_text())["info"]
    assert first == 2 and info["averaged"] == 4  # every iteration from a quarter of each budget on
    final, _ = checkpoint.load(out, "final")
    last, _ = checkpoint.load(out, "last")
    assert not torch.equal(final["agents"]["actor_v.net.0.weight"], last["agents"]["actor_v.net.0.weight"])
    load_policy(out)


def test_snapshots_keep_the_late_iterates_and_load(tmp_path):
    out = tmp_path / "s"
    settings = ["--set", "snapshot_every=1", "--set", "snapshot_from=0.5"]
    assert main(["train", "--variant", "vanilla", "--out", str(out), *TINY, *settings]) == 0
    snaps = sorted(p.name for p in out.glob("snap*.json"))
    assert snaps == ["snap2400.json", "snap3600.json", "snap4800.json"]  # 1,200 agent-steps an iteration
    last, _ = checkpoint.load(out, "snap4800")
    final, _ = checkpoint.load(out, "final")
    assert all(torch.equal(last["agents"][k], v) for k, v in final["agents"].items())
    early, _ = checkpoint.load(out, "snap2400")
    assert not torch.equal(early["agents"]["actor_v.net.0.weight"], final["agents"]["actor_v.net.0.weight"])
    load_policy(out, "snap3600")
    with pytest.raises(ValueError, match="snapshot_from"):
        TrainArgs(variant="vanilla", snapshot_from=1.0)


class _Stop(Exception):
    """Stands for a session that ends in the middle of a run."""


@pytest.mark.parametrize("variant", ["vanilla", "am", "dmps"])
def test_a_resumed_run_is_bit_identical_to_an_uninterrupted_one(variant, tmp_path, monkeypatch):
    from dmps_verify.train import train

    # 3 s episodes, so that scenes end and restart (reset_at) before and after the stop.
    shorter = TrainArgs.sim_config
    short = lambda self, spec: dataclasses.replace(shorter(self, spec), episode_limit_s=3.0)  # noqa: E731
    monkeypatch.setattr(TrainArgs, "sim_config", short)
    base = {"variant": variant, "seed": 1, "steps": 6 * 2 * 12 * 25, "num_envs": 2, "rollout_len": 12}
    base["checkpoint_every"] = 1
    whole = train(TrainArgs(**base, out=str(tmp_path / "whole")))

    def stop_at_4(row):
        if row["iteration"] == 4:
            raise _Stop  # before iteration 4's checkpoint: latest holds iteration 3, scenes under way

    cut = TrainArgs(**base, out=str(tmp_path / "cut"))
    with pytest.raises(_Stop):
        train(cut, progress=stop_at_4)
    resumed = train(cut, resume=True)
    assert resumed.iteration == whole.iteration == 6
    ended = [row["iteration"] for row in whole.history if row["episode_agents"] > 0]
    assert min(ended) <= 3 < 4 < max(ended)  # scenes restarted before the stop and after the resume

    def strip(rows):
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]

    assert json.dumps(strip(resumed.history)) == json.dumps(strip(whole.history))
    assert resumed.next_scenario == whole.next_scenario
    for name in ("final", "latest"):
        a, _ = checkpoint.load(tmp_path / "whole", name)
        b, _ = checkpoint.load(tmp_path / "cut", name)
        flat_a, flat_b = {}, {}
        checkpoint.flatten("s", a, flat_a, {})
        checkpoint.flatten("s", b, flat_b, {})
        assert flat_a.keys() == flat_b.keys()
        for key in flat_a:
            assert torch.equal(flat_a[key], flat_b[key]), key


def test_a_checkpoint_without_its_scenes_resumes_afresh_and_one_with_foreign_scenes_is_refused(tmp_path):
    out = tmp_path / "run"
    assert main(["train", "--variant", "vanilla", "--seed", "1", "--out", str(out), *TINY]) == 0
    state, info = checkpoint.load(out, "latest")
    assert set(state["scenes"]) == {"batch", "state", "obs", "ep_return", "episode_id"}
    args = TrainArgs(**info["args"])
    del state["scenes"]["state"]["status"]  # scenes from a simulator with other fields
    checkpoint.save(out, "latest", state, info)
    with pytest.raises(checkpoint.CheckpointError, match="status"):
        Trainer(args).restore()
    del state["scenes"]  # a checkpoint from before the scenes were saved: they start from new scenarios
    checkpoint.save(out, "latest", state, info)
    tr = Trainer(args)
    tr.restore()
    assert tr.obs is None and tr.iteration == 4
    more = ["--steps", "6000", "--num-envs", "4", "--rollout-len", "12", "--checkpoint-every", "1", "--resume"]
    assert main(["train", "--variant", "vanilla", "--seed", "1", "--out", str(out), *more]) == 0
    assert json.loads((out / "final.json").read_text())["info"]["iteration"] == 5


def test_the_training_curve_runs_to_the_longest_seed_and_averages_the_seeds_that_reached_each_point():
    from dmps_verify.evaluate import training_curve

    def hist(rewards, step=100):
        return [{"agent_steps": step * (i + 1), "step_reward": r} for i, r in enumerate(rewards)]

    short, long_ = hist([1.0] * 4), hist([3.0] * 4 + [5.0] * 4)
    x, mean, std, n = training_curve([short, long_], points=4)  # k = 1: no smoothing
    assert list(x) == [100, 200, 300, 400, 500, 600, 700, 800]
    assert list(n) == [2] * 4 + [1] * 4
    assert list(mean) == [2.0] * 4 + [5.0] * 4
    assert list(std) == [1.0] * 4 + [0.0] * 4
    # A seed logged at twice the rollout size lands on the same agent-steps.
    coarse = hist([3.0] * 4, step=200)
    x, mean, _, n = training_curve([hist([1.0] * 8), coarse], points=4)
    assert list(n) == [1] + [2] * 7 and mean[3] == 2.0
    # Smoothing is a centred moving average: a step in the reward stays where it happened.
    x, mean, _, _ = training_curve([hist([0.0] * 10 + [1.0] * 11)], points=7)  # k = 3
    assert len(x) == 19 and x[0] == 200
    assert mean[list(x).index(1000)] == pytest.approx(1 / 3) and mean[list(x).index(1100)] == pytest.approx(2 / 3)
    with pytest.raises(ValueError):
        training_curve([short, []])
