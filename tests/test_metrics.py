"""Metric definitions: Wilson intervals and the metrics.json schema."""

import pytest
import torch

from controllers.scripted import scripted_action
from sim.config import SimConfig
from sim.env import IntersectionEnv
from sim.metrics import outcomes, rate, summarize, wilson_interval
from sim.scenario import generate


def test_wilson_golden():
    # k = 10, n = 100, z = 1.96: centre (0.1 + 1.9208/100) / 1.038415 = 0.114797,
    # half 1.96 sqrt(0.0009 + 0.0000960) / 1.038415 = 0.059568 -> [0.05523, 0.17437].
    lo, hi = wilson_interval(10, 100)
    assert lo == pytest.approx(0.05523, abs=1e-4) and hi == pytest.approx(0.17437, abs=1e-4)
    assert wilson_interval(0, 50)[0] == 0.0
    r = rate(3, 4)
    assert r["value"] == 75.0 and r["count"] == 3 and r["of"] == 4 and len(r["ci95"]) == 2


def test_summary_schema_and_consistency():
    env = IntersectionEnv(SimConfig(lidar_beams=0), dtype=torch.float64)
    env.reset([generate("medium", s) for s in range(4)])
    while not bool(env.done().all()):
        env.step(scripted_action(env.batch, env.state, env.cfg), observe=False)
    o = outcomes(env.batch, env.state, env.cfg.dt_s)
    m = summarize(o, 4)
    for key in ("collision_rate", "vr_collision_rate", "success_rate"):
        assert set(m[key]) == {"value", "count", "of", "ci95"}
        assert m[key]["of"] == 4 * 15
    for key in ("avg_delay_s", "energy_kwh_per_100km"):
        assert set(m[key]) == {"value", "of"}
    # Collided and succeeded agents are disjoint; split rates never exceed the total's count.
    assert m["collision_rate"]["count"] + m["success_rate"]["count"] <= m["collision_rate"]["of"]
    assert m["vr_collision_rate"]["count"] <= m["collision_rate"]["count"]
    assert m["avg_delay_s"]["value"] > -1e-6  # nobody beats free flow
    assert 5.0 < m["energy_kwh_per_100km"]["value"] < 60.0  # a plausible sedan figure


def test_energy_golden_cruise_and_stop():
    from sim.scenario import AgentSpec, Scenario

    # One vehicle cruising at 13.89 m/s over its 120 m: road load only,
    # F = m g C_rr + 0.5 rho C_d A v^2 = 147.15 + 74.09 = 221.24 N; 221.24 N / 0.9 = 245.8 J/m
    # = 6.83 kWh/100 km (1 kWh = 3.6e6 J, 100 km = 1e5 m).
    scen = Scenario((AgentSpec("vehicle", 0.0, 0, 1, 13.89),))
    env = IntersectionEnv(SimConfig(lidar_beams=0), n_vehicles=1, n_robots=0, dtype=torch.float64)
    env.reset([scen])
    while not bool(env.done().all()):
        env.step(torch.zeros(1, 1, 2, dtype=torch.float64), observe=False)
    m = summarize(outcomes(env.batch, env.state, env.cfg.dt_s), 1)
    assert m["success_rate"]["count"] == 1
    assert m["energy_kwh_per_100km"]["value"] == pytest.approx(6.83, abs=0.05)
    # Braking to a stop from the entry speed is a net cost, never a gain.
    env.reset([scen])
    brake = torch.tensor([[[-8.0, 0.0]]], dtype=torch.float64)
    for _ in range(30):
        env.step(brake, observe=False)
    assert float(summarize(outcomes(env.batch, env.state, env.cfg.dt_s), 1)["energy_kwh_per_100km"]["value"]) > 0
