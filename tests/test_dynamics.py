"""Dynamics invariants: robots stay on their corridors, speeds stay in bounds, newcomers enter clear, golden steps."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sim.config import SimConfig
from sim.dynamics import vehicle_step
from sim.env import IntersectionEnv
from sim.geometry import pairwise_signed_distance
from sim.map import arterial_map
from sim.scenario import generate
from sim.state import ACTIVE, WAITING

D = torch.float64


def test_bicycle_straight_golden():
    # No steering, v = 10 m/s, a = 2 m/s^2 over 0.1 s: v+ = 10.2, moves (10 + 10.2) / 2 * 0.1 = 1.01 m.
    pos, hd, v = vehicle_step(
        torch.zeros(2, dtype=D),
        torch.tensor(0.0, dtype=D),
        torch.tensor(10.0, dtype=D),
        torch.tensor(2.0, dtype=D),
        torch.tensor(0.0, dtype=D),
        2.9,
        13.89,
        0.1,
    )
    assert float(v) == pytest.approx(10.2)
    assert pos.tolist() == pytest.approx([1.01, 0.0])
    assert float(hd) == 0.0


def test_bicycle_turn_golden():
    # delta = 0.6: beta = atan(0.5 tan 0.6) = 0.32969 rad; v = 10 constant;
    # yaw rate = v / 1.45 * sin(beta) = 2.2383 rad/s -> heading after 0.1 s = 0.22383 rad.
    _, hd, _ = vehicle_step(
        torch.zeros(2, dtype=D),
        torch.tensor(0.0, dtype=D),
        torch.tensor(10.0, dtype=D),
        torch.tensor(0.0, dtype=D),
        torch.tensor(0.6, dtype=D),
        2.9,
        13.89,
        0.1,
    )
    beta = math.atan(0.5 * math.tan(0.6))
    assert float(hd) == pytest.approx(10.0 / 1.45 * math.sin(beta) * 0.1)


def test_speed_clamped_at_bounds():
    _, _, v = vehicle_step(
        torch.zeros(2, dtype=D),
        torch.tensor(0.0, dtype=D),
        torch.tensor(13.0, dtype=D),
        torch.tensor(4.0, dtype=D),
        torch.tensor(0.0, dtype=D),
        2.9,
        13.89,
        0.1,
    )
    assert float(v) == pytest.approx(13.4)  # 13 + 4 * 0.1
    _, _, v = vehicle_step(
        torch.zeros(2, dtype=D),
        torch.tensor(0.0, dtype=D),
        torch.tensor(0.3, dtype=D),
        torch.tensor(-8.0, dtype=D),
        torch.tensor(0.0, dtype=D),
        2.9,
        13.89,
        0.1,
    )
    assert float(v) == 0.0


def _distance_to_corridor(p, cor):
    (x0, y0), (x1, y1) = cor.start_xy_m, cor.end_xy_m
    ux, uy = (x1 - x0) / cor.length_m, (y1 - y0) / cor.length_m
    s = (p[0] - x0) * ux + (p[1] - y0) * uy
    s = min(max(s, 0.0), cor.length_m)
    return math.hypot(p[0] - (x0 + s * ux), p[1] - (y0 + s * uy))


@settings(max_examples=20)
@given(seed=st.integers(0, 10_000), action_seed=st.integers(0, 2**31 - 1), scale=st.floats(0.1, 5.0))
def test_robots_on_corridors_and_speeds_bounded(seed, action_seed, scale):
    cfg = SimConfig(lidar_beams=0)
    env = IntersectionEnv(cfg, dtype=D)
    env.reset([generate("dense", seed)])
    world = arterial_map()
    g = torch.Generator().manual_seed(action_seed)
    # Actions up to `scale` times the bounds (8 m/s^2, 0.6 rad), so many are out of range.
    bound = torch.tensor([8.0, 0.6], dtype=D)
    for _ in range(20):
        step_actions = (2 * torch.rand(1, 25, 2, generator=g, dtype=D) - 1) * bound * scale
        for _ in range(5):  # each drawn action is held for 0.5 s, to cover 10 s
            env.step(step_actions, observe=False)
        st_ = env.state
        speed = st_.speed_mps[0]
        assert (speed >= 0).all()
        assert (speed[:10] <= cfg.vehicle.speed_max_mps + 1e-12).all()
        assert (speed[10:] <= cfg.robot.speed_max_mps + 1e-12).all()
        for k in range(10, 25):
            if int(st_.status[0, k]) != ACTIVE:
                continue
            cor = world.corridors[int(env.batch.route[0, k])]
            assert _distance_to_corridor(st_.pos_m[0, k].tolist(), cor) <= 1e-6
            dh = math.remainder(float(st_.heading_rad[0, k]) - cor.heading_rad, math.pi)
            assert abs(dh) <= 1e-9


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), action_seed=st.integers(0, 2**31 - 1), scale=st.floats(0.0, 1.5))
def test_a_newcomer_never_enters_onto_a_footprint_standing_at_that_instant(seed, action_seed, scale):
    # Each step, the agents that entered at its end are compared with every footprint standing at that
    # instant: the agents that acted in the step (those that ended in it included) and the other newcomers.
    env = IntersectionEnv(SimConfig(lidar_beams=0), dtype=D)
    env.reset([generate("dense", seed)])
    g = torch.Generator().manual_seed(action_seed)
    bound = torch.tensor([8.0, 0.6], dtype=D)
    entered_total = 0
    for _ in range(100):
        actions = (2 * torch.rand(1, 25, 2, generator=g, dtype=D) - 1) * bound * scale
        was_waiting = env.state.status[0] == WAITING
        res = env.step(actions, observe=False)
        st_ = env.state
        entered = was_waiting & (st_.status[0] == ACTIVE)
        standing = res.acted[0] | entered
        sd = pairwise_signed_distance(st_.pos_m, st_.heading_rad, env.batch.half_extent_m)[0]
        for i in torch.nonzero(entered).flatten().tolist():
            others = standing.clone()
            others[i] = False
            assert bool((sd[i][others] >= 0.0).all()), f"agent {i} entered at step {int(st_.step[0])} onto another"
        entered_total += int(entered.sum())
        if bool(res.done[0]):
            break
    assert entered_total > 0


def test_nan_action_raises_and_clipping_is_counted():
    env = IntersectionEnv(SimConfig(lidar_beams=0), dtype=D)
    env.reset([generate("light", 3)])
    act = torch.zeros(1, env.n_slots, 2, dtype=D)
    act[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN action"):
        env.step(act)
    active = env.state.active[0]
    act = torch.zeros(1, env.n_slots, 2, dtype=D)
    act[0, :, 0] = 100.0  # beyond every accel bound
    res = env.step(act)
    # One clipped component per agent that was active (robots' unused component is not counted).
    assert int(res.info.clipped[0]) == int(active.sum())
    assert int(env.state.clipped[0]) == int(active.sum())
