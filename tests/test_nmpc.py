"""Sampled NMPC: a hand-solved optimum, multi-start, the FCL re-check, the fixed-first-action mode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.nmpc import NMPCConfig, default_starts, problem_from_scene, safe_continuation, solve_multistart
from controllers.scene import cv_prediction, disc_cover, scene_from_agents
from sim.config import SimConfig

CFG = SimConfig()


def head_on_case(gap_m: float):
    """Robot 0 at speed 0.5 m/s heading north; robot 1 standing still ``gap_m`` (centre to centre) ahead."""
    scene = scene_from_agents(
        [
            dict(kind="robot", x=-4.0, y=-3.0, heading=math.pi / 2, speed=0.5, s=8.0),
            dict(kind="robot", x=-4.0, y=-3.0 + gap_m, heading=-math.pi / 2, speed=0.0),
        ],
        CFG,
    )
    return scene


def test_head_on_first_action_matches_hand_optimum():
    """With rho = 0 only u_0 is penalised, so u_0* is the largest acceleration (nominal +1) after which
    full braking (-1 m/s^2) still stops short. Robot discs: 2 of r = hypot(0.175, 0.3) = 0.34731 at
    +-0.175 m; the facing discs are 0.35 m closer than the centres, so the centres must stay
    0.35 + 2 r + margin = 0.35 + 0.69462 + 0.05 = 1.09462 m apart. With the gap 1.29462 m the ego may
    move s_lim = 0.2 m.
    Step 0 at a: v1 = 0.5 + 0.1 a, s1 = 0.1 (0.5 + v1) / 2 = 0.05 + 0.005 a. Braking in steps of
    dt = 0.1 s: with v1 in [0.5, 0.6) there are 5 full steps (distance 0.1 * 5 * (v1 - 0.05 * 5)) and
    a last partial one from f = v1 - 0.5 to 0 (distance 0.05 f). So
    s_stop = 0.05 + 0.005 a + 0.5 (0.25 + 0.1 a) + 0.05 (0.1 a) = 0.175 + 0.06 a = 0.2  ->  a* = 5 / 12."""
    r = disc_cover((0.35, 0.3)).radius_m
    cfg = NMPCConfig(horizon=10, rho=0.0, margin_m=0.05)
    gap = 0.35 + 2 * r + cfg.margin_m + 0.2
    scene = head_on_case(gap)
    pred = cv_prediction(scene, np.array([1]), cfg.horizon)
    p = problem_from_scene(scene, 0, np.array([1.0, 0.0]), pred)
    res = solve_multistart(p, cfg)
    assert res.feasible
    assert res.action[0] == pytest.approx(5 / 12, abs=1e-3)
    assert res.fcl_clean


def dense_state(seed: int, steps: int):
    from controllers.scene import scene_from_state
    from controllers.scripted import scripted_action
    from sim.env import IntersectionEnv
    from sim.scenario import generate
    from sim.spaces import normalize_action

    env = IntersectionEnv(CFG, 10, 15)
    env.reset([generate("dense", seed)])
    for _ in range(steps):
        env.step(scripted_action(env.batch, env.state, CFG))
    nominal = normalize_action(scripted_action(env.batch, env.state, CFG), env.stepper.low, env.stepper.high)
    return scene_from_state(env.batch, env.state, 0, CFG), nominal[0].double().numpy()


@pytest.mark.parametrize("seed", [3, 8])
def test_multistart_never_worse_than_its_best_start_and_fcl_clean(seed):
    scene, nominal = dense_state(seed, 60)
    cfg = NMPCConfig(horizon=10)
    checked = 0
    for i in np.nonzero(scene.active & scene.is_vehicle)[0][:3]:
        nb = scene.neighbours(int(i), 25.0, 6)
        p = problem_from_scene(scene, int(i), nominal[i], cv_prediction(scene, nb, cfg.horizon))
        if p.obstacles_r.size > cfg.max_obstacle_discs:
            continue
        res = solve_multistart(p, cfg, default_starts(p, cfg))
        feas = [s for s in res.starts if s.feasible]
        assert len(res.starts) >= 4
        if not feas:
            assert res.action is None
            continue
        assert res.objective <= min(s.objective for s in feas) + 1e-9
        assert res.fcl_clean is True
        assert res.spread >= 0.0
        checked += 1
    assert checked >= 1


def test_fixed_first_action_mode():
    """After full acceleration the robot of the head-on case cannot stop in time; after braking it can."""
    r = disc_cover((0.35, 0.3)).radius_m
    cfg = NMPCConfig(horizon=10, rho=0.0, margin_m=0.05)
    scene = head_on_case(0.35 + 2 * r + cfg.margin_m + 0.2)
    p = problem_from_scene(scene, 0, np.array([1.0, 0.0]), cv_prediction(scene, np.array([1]), cfg.horizon))
    assert not safe_continuation(p, np.array([1.0, 0.0]), cfg).feasible  # needs u0 <= 5/12
    ok = safe_continuation(p, np.array([0.3, 0.0]), cfg)
    assert ok.feasible and ok.action[0] == pytest.approx(0.3)
