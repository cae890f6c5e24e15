"""Batched stepping equals a per-scenario loop; determinism; reset of one index; sensors."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from controllers.scripted import scripted_action
from sim.config import SimConfig
from sim.env import IntersectionEnv
from sim.geometry import pairwise_signed_distance
from sim.scenario import AgentSpec, Scenario, generate
from sim.sensors import lidar_scan
from sim.spaces import PROPRIO_FEATURES
from sim.state import ACTIVE, COLLIDED, EMPTY, FINISHED, OFFROAD, WAITING, on_map_of

D = torch.float64


def _rollout(scenarios, steps, chunk=64, lidar=8):
    env = IntersectionEnv(SimConfig(lidar_beams=lidar, chunk_size=chunk), dtype=D)
    obs = [env.reset(scenarios)]
    poses = []
    for _ in range(steps):
        res = env.step(scripted_action(env.batch, env.state, env.cfg))
        obs.append(res.obs)
        poses.append(torch.cat((env.state.pos_m, env.state.heading_rad[..., None]), -1))
    return env, torch.stack(obs, 1), torch.stack(poses, 1)


def test_batched_equals_per_scenario_loop():
    scenarios = [generate("dense", s) for s in (11, 12, 13, 14, 15)]
    env_b, obs_b, poses_b = _rollout(scenarios, 120, chunk=2)  # chunks of 2, 2 and 1
    for k, scen in enumerate(scenarios):
        env_1, obs_1, poses_1 = _rollout([scen], 120)
        # Vectorised math kernels may round the tail of a loop differently from its body, so
        # values may differ in the last bit (seen: 1.1e-16 in one gap feature); events match exactly.
        assert torch.allclose(poses_b[k], poses_1[0], rtol=0, atol=1e-12)
        assert torch.allclose(obs_b[k], obs_1[0], rtol=0, atol=1e-12)
        assert torch.equal(env_b.state.status[k], env_1.state.status[0])
        assert torch.equal(env_b.state.end_step[k], env_1.state.end_step[0])


def test_same_seed_identical_trajectory_and_order_independent():
    a = [generate("medium", 5), generate("medium", 6)]
    _, _, p1 = _rollout(a, 80)
    _, _, p2 = _rollout([generate("medium", 5), generate("medium", 6)], 80)
    _, _, p3 = _rollout(a[::-1], 80)
    assert torch.equal(p1, p2)
    assert torch.equal(p1[0], p3[1]) and torch.equal(p1[1], p3[0])


def test_reset_at_resets_one_index_only():
    env = IntersectionEnv(SimConfig(lidar_beams=0), dtype=D)
    env.reset([generate("dense", 1), generate("dense", 2)])
    for _ in range(30):
        env.step(scripted_action(env.batch, env.state, env.cfg), observe=False)
    before = env.state.pos_m[1].clone()
    env.reset_at(0, generate("light", 9))
    assert int(env.state.step[0]) == 0 and int(env.state.step[1]) == 30
    assert torch.equal(env.state.pos_m[1], before)
    # Slot layout stays 10 + 15; the light scenario uses 3 + 4 of them.
    assert int(env.batch.present[0].sum()) == 7
    fresh = IntersectionEnv(SimConfig(lidar_beams=0), dtype=D)
    fresh.reset([generate("light", 9)])
    assert torch.equal(env.state.pos_m[0], fresh.state.pos_m[0])
    with pytest.raises(IndexError):
        env.reset_at(5, generate("light", 9))


def test_spawn_waits_for_clear_entry():
    # Two robots on one corridor, the second due 0.1 s after the first. The first is stopped by
    # the actions, so the second must wait until the first has moved on.
    scen = Scenario(
        (
            AgentSpec("robot", 0.0, 0, 1, 1.0),
            AgentSpec("robot", 1.5, 0, 1, 1.0),
        )
    )
    env = IntersectionEnv(SimConfig(lidar_beams=0), n_vehicles=0, n_robots=2, dtype=D)
    env.reset([scen])
    stop = torch.tensor([[[-1.0, 0.0], [0.0, 0.0]]], dtype=D)
    for _ in range(20):  # brake from 1 m/s to 0 within 1 s, then stand for another second
        env.step(stop, observe=False)
    assert int(env.state.status[0, 1]) == WAITING  # due at 1.5 s, but the entry is blocked
    go = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]], dtype=D)
    for _ in range(40):
        env.step(go, observe=False)
    assert int(env.state.status[0, 1]) == ACTIVE
    assert int(env.state.spawn_step[0, 1]) > 20


def test_an_agent_that_ends_in_a_step_blocks_the_entry_it_ends_on():
    # A vehicle of the eastbound inner lane has drifted into the westbound inner lane and finishes
    # at x = 60, on that lane's entry, in the very step in which a westbound vehicle is due there.
    # At that instant its footprint still stands on the entry, so the newcomer waits one step.
    scen = Scenario((AgentSpec("vehicle", 0.0, 0, 1, 10.0), AgentSpec("vehicle", 0.5, 2, -1, 5.0)))
    env = IntersectionEnv(SimConfig(lidar_beams=0), n_vehicles=2, n_robots=0, dtype=D)
    env.reset([scen])
    coast = torch.zeros(1, 2, 2, dtype=D)
    for _ in range(4):
        env.step(coast, observe=False)
    pos = env.state.pos_m.clone()
    pos[0, 0] = torch.tensor([59.2, 1.75], dtype=D)
    env.state = dataclasses.replace(
        env.state,
        pos_m=pos,
        heading_rad=torch.zeros_like(env.state.heading_rad),
        s_m=torch.tensor([[119.2, 0.0]], dtype=D),
    )
    env.step(coast, observe=False)  # t = 0.5 s: vehicle 0 reaches s = 120.2 m and finishes
    assert int(env.state.status[0, 0]) == FINISHED
    last = env.state.pos_m[0, 0], env.state.heading_rad[0, 0]
    entry = env.batch.entry_xy_m[0, 1], env.batch.route_heading_rad[0, 1]
    half = env.batch.half_extent_m
    sd = pairwise_signed_distance(torch.stack((last[0], entry[0]))[None], torch.stack((last[1], entry[1]))[None], half)
    assert float(sd[0, 0, 1]) < -1.0  # the newcomer's entry box overlaps the finished car's last pose
    assert int(env.state.status[0, 1]) == WAITING
    env.step(coast, observe=False)
    assert int(env.state.status[0, 1]) == ACTIVE and int(env.state.spawn_step[0, 1]) == 6


def test_lidar_golden():
    # Observer at the origin facing +x; a robot box (half 0.35 x 0.3) at (10, 0) and the road edge
    # at y = 7: beam 0 hits the robot at 10 - 0.35 = 9.65; beam 90 deg hits the edge at 7.
    pos = torch.tensor([[[0.0, 0.0], [10.0, 0.0]]], dtype=D)
    hd = torch.zeros(1, 2, dtype=D)
    half = torch.tensor([[2.35, 0.95], [0.35, 0.3]], dtype=D)
    active = torch.ones(1, 2, dtype=torch.bool)
    scan = lidar_scan(pos, hd, half, active, 4, 30.0)
    assert scan[0, 0].tolist() == pytest.approx([9.65, 7.0, 30.0, 7.0])
    # From the robot looking back (beam 180 deg = index 2): the car's front at 2.35 -> 10 - 2.35.
    assert float(scan[0, 1, 2]) == pytest.approx(10.0 - 0.35 - 2.35 + 0.35)
    # An inactive box is invisible.
    scan = lidar_scan(pos, hd, half, torch.tensor([[True, False]]), 4, 30.0)
    assert float(scan[0, 0, 0]) == pytest.approx(30.0)


def test_observation_layout_and_inactive_zero():
    env = IntersectionEnv(SimConfig(lidar_beams=16, k_nearest=4), dtype=D)
    obs = env.reset([generate("dense", 3)])
    assert obs.shape == (1, 25, 14 + 4 * 12 + 16)
    plain = IntersectionEnv(SimConfig(lidar_beams=16, k_nearest=4, encounter_features=False), dtype=D)
    assert plain.reset([generate("dense", 3)]).shape == (1, 25, 14 + 4 * 9 + 16)
    waiting = ~env.state.active[0]
    assert waiting.any() and (obs[0][waiting] == 0).all()
    assert torch.isfinite(obs).all()
    active = env.state.active[0]
    assert (obs[0, active, 0] == 1).all()


def test_encounter_features_by_hand():
    from sim.sensors import ENCOUNTER_SCALE_M, TCPA_HORIZON_S, encounter_features

    # Head-on at 2 m/s closing, 10 m apart, offset 1 m sideways: CPA after 5 s at 1 m.
    rel = torch.tensor([[10.0, 1.0]], dtype=D)
    dv = torch.tensor([[-2.0, 0.0]], dtype=D)
    close, tcpa, cpa = encounter_features(rel, dv, torch.tensor([9.0], dtype=D), torch.tensor([0.5], dtype=D))
    assert float(close[0]) == pytest.approx(math.exp(-9.0 / ENCOUNTER_SCALE_M))
    assert float(tcpa[0]) == pytest.approx(5.0 / TCPA_HORIZON_S)
    assert float(cpa[0]) == pytest.approx(math.exp(-0.5 / ENCOUNTER_SCALE_M))
    # Separating: the closest approach is now; no relative motion: also now.
    for v in ([2.0, 0.0], [0.0, 0.0]):
        _, tcpa, cpa = encounter_features(
            rel, torch.tensor([v], dtype=D), torch.tensor([9.0], dtype=D), torch.tensor([0.5], dtype=D)
        )
        assert float(tcpa[0]) == 0.0
        assert float(cpa[0]) == pytest.approx(math.exp(-(math.hypot(10.0, 1.0) - 0.5) / ENCOUNTER_SCALE_M))
    # Overlapping footprints: closeness saturates at 1.
    close, _, _ = encounter_features(rel, dv, torch.tensor([-0.2], dtype=D), torch.tensor([0.5], dtype=D))
    assert float(close[0]) == 1.0


def test_crossing_features_by_hand():
    """Who reaches the point where two heading lines cross first, seen from both agents: the lead is
    antisymmetric, and followers, oncoming agents and crossings behind someone give nothing."""
    from sim.sensors import TCPA_HORIZON_S, crossing_features

    def feats(rel, h_ego, h_other, v_ego, v_other):
        t = lambda x: torch.tensor([x], dtype=D)  # noqa: E731
        return [
            float(f[0])
            for f in crossing_features(torch.tensor([rel], dtype=D), t(h_ego), t(h_other), t(v_ego), t(v_other), 30.0)
        ]

    # The ego heads east at 2 m/s; the other, 10 m east and 10 m south, heads north at 1 m/s. The lines
    # cross at (10, 0), 10 m from each: the ego is there after 5 s, the other after 10 s.
    east, north = 0.0, math.pi / 2
    assert feats([10.0, -10.0], east, north, 2.0, 1.0) == pytest.approx([1.0, 5.0 / TCPA_HORIZON_S, 10.0 / 30.0])
    assert feats([-10.0, 10.0], north, east, 1.0, 2.0) == pytest.approx([1.0, -5.0 / TCPA_HORIZON_S, 10.0 / 30.0])
    # A standing agent is timed at the speed floor (0.5 m/s: 20 s), and the lead is clipped.
    assert feats([10.0, -10.0], east, north, 2.0, 0.0)[1] == 1.0
    # A leader in the same lane, an oncoming agent, a crossing already behind the ego, one past the range.
    assert feats([10.0, 0.0], east, east, 2.0, 1.0) == [0.0, 0.0, 0.0]
    assert feats([10.0, 1.0], east, math.pi, 2.0, 1.0) == [0.0, 0.0, 0.0]
    assert feats([-10.0, -10.0], east, north, 2.0, 1.0) == [0.0, 0.0, 0.0]
    assert feats([40.0, -10.0], east, north, 2.0, 1.0) == [0.0, 0.0, 0.0]


def test_crossing_features_extend_the_object_list_and_train_args_switch_them_on():
    from dmps_verify.train import TrainArgs, variant_spec
    from sim.spaces import CROSSING_FEATURES, object_features, obs_dim

    cfg = TrainArgs(crossing=True).sim_config(variant_spec("dmps"))
    assert cfg.crossing_features and object_features(cfg)[-3:] == CROSSING_FEATURES
    plain = TrainArgs().sim_config(variant_spec("dmps"))
    assert obs_dim(cfg) == obs_dim(plain) + cfg.k_nearest * len(CROSSING_FEATURES)
    env = IntersectionEnv(cfg, dtype=D)
    obs = env.reset([generate("dense", 1)])
    for _ in range(30):
        obs = env.step(scripted_action(env.batch, env.state, env.cfg)).obs
    assert obs.shape[-1] == obs_dim(cfg)
    objects = obs[..., len(PROPRIO_FEATURES) : len(PROPRIO_FEATURES) + cfg.k_nearest * len(object_features(cfg))]
    crosses = objects.reshape(*obs.shape[:-1], cfg.k_nearest, -1)[..., -3]
    assert set(crosses.unique().tolist()) == {0.0, 1.0}  # some listed pairs cross in a dense scene, some do not


def test_episode_ends_and_freezes():
    env = IntersectionEnv(SimConfig(lidar_beams=0, episode_limit_s=2.0), dtype=D)
    env.reset([generate("light", 0)])
    for _ in range(25):
        res = env.step(scripted_action(env.batch, env.state, env.cfg), observe=False)
    assert bool(res.done[0]) and int(env.state.step[0]) == 20
    assert not res.acted.any() and math.isclose(float(res.reward.abs().sum()), 0.0)


def test_lane_keeping_term_rewards_steering_back_to_the_lane_centre():
    """The lane term is potential-based: a step towards the centre line earns what a step away from
    it costs, and robots never get it."""
    scen = Scenario((AgentSpec("vehicle", 0.0, 0, 1, 10.0), AgentSpec("robot", 0.0, 0, 1, 1.0)))
    env = IntersectionEnv(SimConfig(lidar_beams=0), n_vehicles=1, n_robots=1, dtype=D)
    w = env.cfg.reward.lane_keeping
    env.reset([scen])
    left = torch.tensor([[[0.0, 0.3], [0.0, 0.0]]], dtype=D)
    total = 0.0
    for _ in range(5):
        r = env.step(left)
        total += float(r.terms["lane"][0, 0])
        assert float(r.terms["lane"][0, 1]) == 0.0
    # Straight entry: the offset after the turn-in, measured from the lane's centre line.
    rel = env.state.pos_m[0, 0] - env.batch.entry_xy_m[0, 0]
    unit = env.batch.route_unit[0, 0]
    offset = float(unit[0] * rel[1] - unit[1] * rel[0])
    assert offset > 0.05
    assert total == pytest.approx(-w * offset / 3.5, rel=1e-9)
    # Steering back: once the heading points at the centre line the term pays; over the whole
    # manoeuvre it telescopes to minus the final |offset|.
    back = torch.tensor([[[0.0, -0.3], [0.0, 0.0]]], dtype=D)
    gains = [float(env.step(back).terms["lane"][0, 0]) for _ in range(8)]
    assert max(gains) > 0.0
    rel = env.state.pos_m[0, 0] - env.batch.entry_xy_m[0, 0]
    final = abs(float(unit[0] * rel[1] - unit[1] * rel[0]))
    assert total + sum(gains) == pytest.approx(-w * final / 3.5, rel=1e-9)


def test_approach_ranking_lists_the_closing_agent_first():
    from sim.sensors import nearest_partners

    # ego at the origin, still; agent 1 is 5 m away and moving away at 2 m/s; agent 2 is 20 m away
    # and closing at 8 m/s (at the origin in 2.5 s); agent 3 is 31 m away (out of range)
    pos = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [0.0, 20.0], [31.0, 0.0]]], dtype=D)
    vel = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [0.0, -8.0], [-20.0, 0.0]]], dtype=D)
    active = torch.ones(1, 4, dtype=torch.bool)
    idx, ok = nearest_partners(pos, active, 3, 30.0)
    assert idx[0, 0].tolist()[:2] == [1, 2] and ok[0, 0].tolist() == [True, True, False]
    idx, ok = nearest_partners(pos, active, 3, 30.0, vel)
    assert idx[0, 0].tolist()[:2] == [2, 1] and ok[0, 0].tolist() == [True, True, False]
    with pytest.raises(ValueError, match="object_ranking"):
        SimConfig(object_ranking="nearest")


def test_clock_feature_and_timeout_penalty():
    from dataclasses import replace

    from sim.config import RewardConfig
    from sim.state import FINISHED

    base = SimConfig(lidar_beams=0, episode_limit_s=2.0)
    cfg = replace(base, clock_feature=True, reward=replace(RewardConfig(), timeout=3.0))
    # A robot due at once and one due after the limit (so it stays waiting, its observation zero).
    scen = [Scenario((AgentSpec("robot", 0.0, 0, 1, 1.0), AgentSpec("robot", 5.0, 1, 1, 1.0)))]
    plain = IntersectionEnv(base, n_vehicles=0, n_robots=2, dtype=D)
    clocked = IntersectionEnv(cfg, n_vehicles=0, n_robots=2, dtype=D)
    o_plain, o_clock = plain.reset(scen), clocked.reset(scen)
    assert o_clock.shape[-1] == o_plain.shape[-1] + 1 == clocked.obs_dim
    active = clocked.state.active[0]
    assert active.tolist() == [True, False]
    assert (o_clock[0, active, -1] == 1.0).all() and (o_clock[0, ~active, -1] == 0).all()
    torch.testing.assert_close(o_clock[..., :-1], o_plain)
    for k in range(1, 21):
        act = scripted_action(clocked.batch, clocked.state, clocked.cfg)
        r_plain, r_clock = plain.step(act), clocked.step(act)
        on = clocked.state.active[0]
        torch.testing.assert_close(r_clock.obs[0, on, -1], torch.full((int(on.sum()),), 1 - k / 20, dtype=D))
        if k < 20:  # the penalty falls on the last step only
            torch.testing.assert_close(r_clock.reward, r_plain.reward)
    # The robot cannot finish 22 m in 2 s: it is charged on the last step; the waiting one is not.
    assert not (clocked.state.status == FINISHED).any()
    charged = r_clock.terms["timeout"] != 0
    assert charged.tolist() == [[True, False]] and torch.equal(charged, r_clock.acted)
    torch.testing.assert_close(r_clock.reward - r_plain.reward, -3.0 * r_clock.acted.to(D))


def test_a_footprint_is_on_the_map_while_active_and_at_the_one_pose_it_ended():
    w, a, f, c, o, e = WAITING, ACTIVE, FINISHED, COLLIDED, OFFROAD, EMPTY
    status = np.array(
        [  # poses down, slots across
            [w, a, e, w, f],
            [a, c, e, w, f],
            [a, c, e, a, f],
            [f, c, e, o, f],
            [f, c, e, o, f],
        ],
        dtype=np.int8,
    )
    expected = np.array(
        [
            [0, 1, 0, 0, 1],
            [1, 1, 0, 0, 0],
            [1, 0, 0, 1, 0],
            [1, 0, 0, 1, 0],
            [0, 0, 0, 0, 0],
        ],
        dtype=bool,
    )
    np.testing.assert_array_equal(on_map_of(status), expected)
