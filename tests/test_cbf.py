"""CBF-QP filter: OSQP against cvxpy, constraint satisfaction, the infeasible fallback, the shield."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.cbf import CBFConfig, CBFFilter, build_problem, build_problems, solve_cvxpy
from controllers.scene import Scene, disc_cover, scene_from_agents
from sim.config import SimConfig

CFG = SimConfig()
V_HALF = (CFG.vehicle.length_m / 2, CFG.vehicle.width_m / 2)
R_HALF = (CFG.robot.length_m / 2, CFG.robot.width_m / 2)


def make_scene(agents: list[dict]) -> Scene:
    return scene_from_agents(agents, CFG)


@st.composite
def scenes(draw):
    """An ego (vehicle or robot) with 1-4 neighbours around it, clear of it at the start."""
    ego_vehicle = draw(st.booleans())
    agents = []
    if ego_vehicle:
        agents.append(
            dict(
                kind="vehicle",
                x=draw(st.floats(-40, 40)),
                y=draw(st.sampled_from([-5.25, -1.75, 1.75, 5.25])) + draw(st.floats(-0.5, 0.5)),
                heading=draw(st.sampled_from([0.0, math.pi])) + draw(st.floats(-0.2, 0.2)),
                speed=draw(st.floats(0, CFG.vehicle.speed_max_mps)),
                steer=draw(st.floats(-0.3, 0.3)),
            )
        )
    else:
        agents.append(
            dict(
                kind="robot",
                x=draw(st.sampled_from([-12.0, -4.0, 4.0, 12.0])),
                y=draw(st.floats(-10, 10)),
                heading=draw(st.sampled_from([math.pi / 2, -math.pi / 2])),
                speed=draw(st.floats(0, CFG.robot.speed_max_mps)),
            )
        )
    ego = agents[0]
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["vehicle", "robot"]))
        ang = draw(st.floats(-math.pi, math.pi))
        # Centres farther apart than the two half diagonals: the boxes do not overlap (the
        # simulator never hands the filter an overlapping pair; a collision ends the agent).
        reach = math.hypot(*V_HALF) if ego_vehicle else math.hypot(*R_HALF)
        reach += math.hypot(*V_HALF) if kind == "vehicle" else math.hypot(*R_HALF)
        dist = draw(st.floats(reach + 0.05, reach + 15.0))
        agents.append(
            dict(
                kind=kind,
                x=ego["x"] + dist * math.cos(ang),
                y=ego["y"] + dist * math.sin(ang),
                heading=draw(st.floats(-math.pi, math.pi)),
                speed=draw(st.floats(0, 13.0 if kind == "vehicle" else 1.389)),
            )
        )
    nominal = np.array([draw(st.floats(-1, 1)), draw(st.floats(-1, 1)) if ego_vehicle else 0.0])
    return make_scene(agents), nominal


@settings(max_examples=500, deadline=None)
@given(scenes())
def test_osqp_matches_cvxpy(case):
    scene, nominal = case
    p = build_problem(scene, 0, nominal)
    r = CBFFilter().solve_problem(p)
    u_ref, s_ref, status = solve_cvxpy(p)
    assert status in ("optimal", "optimal_inaccurate")
    assert np.all(np.isfinite(r.qp_action))
    assert np.abs(r.qp_action - u_ref).max() <= 1e-4, (r.status, r.qp_action, u_ref, r.slack, s_ref)
    # Zero slack: every constraint of the QP holds at the returned action.
    if r.status == "optimal":
        assert r.slack == 0.0
        assert np.all(p.A @ r.action >= p.b - 1e-6)
        assert np.all(r.action >= p.u_lo - 1e-9) and np.all(r.action <= p.u_hi + 1e-9)


def test_a_relaxed_qp_osqp_stalls_on_is_solved_by_the_interior_point_fallback():
    """A vehicle whose barrier rows need slack, with rows nearly parallel to the steering axis: ADMM ran out of
    iterations even at 1e-8 (found by Hypothesis above). The Clarabel fallback gives cvxpy's optimum."""
    scene = make_scene(
        [
            dict(kind="vehicle", x=0.0, y=-5.25, heading=0.0, speed=7.5, steer=0.0),
            dict(kind="robot", x=5.0, y=-5.25, heading=2.5, speed=1.0),
        ]
    )
    p = build_problem(scene, 0, np.zeros(2))
    f = CBFFilter()
    r = f.solve_problem(p)
    u_ref, s_ref, status = solve_cvxpy(p)
    assert status == "optimal" and s_ref > 0.0
    assert r.status == "relaxed" and abs(r.slack - s_ref) <= 1e-6
    assert np.abs(r.qp_action - u_ref).max() <= 1e-4
    assert f.solver(0, relaxed=True).n_fallbacks == 1
    # The next decision of that slot warm-starts from a clean state and still matches.
    r2 = f.solve_problem(build_problem(scene, 0, np.array([0.2, -0.1])))
    u2, _, _ = solve_cvxpy(build_problem(scene, 0, np.array([0.2, -0.1])))
    assert np.abs(r2.qp_action - u2).max() <= 1e-4


def test_warm_started_filter_matches_cold_solves():
    """The same OSQP instance, reused over a sequence of changing problems, gives cold-solve answers."""
    rng = np.random.default_rng(0)
    filt = CBFFilter()
    for k in range(60):
        scene = make_scene(
            [
                dict(kind="vehicle", x=0.0, y=-1.75, heading=0.0, speed=8.0 + 0.05 * k),
                dict(kind="robot", x=14.0 - 0.1 * k, y=-1.75 + rng.uniform(-2, 2), heading=math.pi / 2, speed=1.0),
                dict(kind="vehicle", x=-12.0, y=-1.75, heading=0.0, speed=10.0),
            ]
        )
        nominal = rng.uniform(-1, 1, 2)
        p = build_problem(scene, 0, nominal)
        warm = filt.solve_problem(p, slot=0)
        cold = CBFFilter().solve_problem(p, slot=0)
        assert np.abs(warm.qp_action - cold.qp_action).max() <= 1e-5


def test_infeasible_state_brakes_with_flag():
    """A vehicle at 13.9 m/s, 5 m (bumper to robot centre) from a robot standing in its lane."""
    gap = 5.0 + CFG.vehicle.length_m / 2
    scene = make_scene(
        [
            dict(kind="vehicle", x=0.0, y=-1.75, heading=0.0, speed=13.9),
            dict(kind="robot", x=gap, y=-1.75, heading=math.pi / 2, speed=0.0),
        ]
    )
    r = CBFFilter().filter(scene, 0, np.array([0.5, 0.0]))
    assert r.infeasible and r.status == "infeasible"
    assert r.slack > CBFConfig().max_slack
    assert np.all(np.isfinite(r.action)) and np.all(np.isfinite(r.action_phys))
    assert r.action[0] == pytest.approx(-1.0)  # full braking, -8 m/s^2
    assert r.action_phys[0] == pytest.approx(CFG.vehicle.accel_min_mps2)
    assert r.active == () or all(isinstance(a, str) for a in r.active)


def test_clear_road_passes_nominal_through():
    scene = make_scene(
        [
            dict(kind="vehicle", x=0.0, y=-1.75, heading=0.0, speed=8.0),
            dict(kind="robot", x=-25.0, y=9.0, heading=math.pi / 2, speed=1.0),
        ]
    )
    nominal = np.array([0.3, 0.05])
    r = CBFFilter().filter(scene, 0, nominal)
    assert r.status == "optimal" and not r.infeasible
    np.testing.assert_allclose(r.action, nominal, atol=1e-6)


def test_disc_cover_covers_the_box():
    """Golden values: a 4.7 x 1.9 m car gets ceil(2.35 / 0.95) = 3 discs at -1.567, 0, 1.567 m with
    r = hypot(0.78333, 0.95) = sqrt(0.61361 + 0.90250) = 1.23130 m; a 0.7 x 0.6 m robot ceil(0.35 / 0.3) = 2 discs at
    +-0.175 m with r = hypot(0.175, 0.3) = 0.3473 m. Every box corner lies inside some disc."""
    car = disc_cover(V_HALF)
    np.testing.assert_allclose(car.offsets_m, [-2.35 * 2 / 3, 0.0, 2.35 * 2 / 3], atol=1e-12)
    assert car.radius_m == pytest.approx(1.23130, abs=1e-5)
    rob = disc_cover(R_HALF)
    np.testing.assert_allclose(rob.offsets_m, [-0.175, 0.175], atol=1e-12)
    assert rob.radius_m == pytest.approx(math.hypot(0.175, 0.3))
    for half, cov in ((V_HALF, car), (R_HALF, rob)):
        for x in np.linspace(-half[0], half[0], 41):
            for y in (-half[1], half[1]):
                assert np.min(np.hypot(x - cov.offsets_m, y)) <= cov.radius_m + 1e-12


def test_cbf_shield_runs_in_the_simulator():
    from dmps_verify.simulate import make_controller, run_episodes, scenarios_for

    ctrl = make_controller("cbf", CFG)
    res = run_episodes(scenarios_for("light", 1, 5), ctrl, CFG)
    stats = ctrl.stats.as_dict()
    assert stats["decisions"] > 100
    assert res.metrics["collision_rate"]["value"] == 0.0


def _same_problem(p, q):
    assert p.is_vehicle == q.is_vehicle
    assert p.A.shape == q.A.shape and (p.row_meta == q.row_meta).all()
    np.testing.assert_allclose(p.A, q.A, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p.b, q.b, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(p.nominal, q.nominal)
    np.testing.assert_allclose(p.u_lo, q.u_lo, atol=1e-12)
    np.testing.assert_allclose(p.u_hi, q.u_hi, atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(scenes(), st.integers(0, 2**31 - 1))
def test_scene_builder_equals_per_agent_builder(case, seed):
    """build_problems (vectorised over a scene) gives every agent the rows build_problem gives it."""
    scene, _ = case
    nominal = np.random.default_rng(seed).uniform(-1, 1, (scene.n, 2))
    many = build_problems(scene, nominal)
    assert sorted(many) == list(range(scene.n))
    for i, p in many.items():
        _same_problem(p, build_problem(scene, i, nominal[i]))


def test_scene_builder_on_dense_traffic():
    from controllers.scene import scene_from_state
    from controllers.scripted import scripted_action
    from sim.env import IntersectionEnv
    from sim.scenario import generate
    from sim.spaces import normalize_action

    env = IntersectionEnv(CFG)
    env.reset([generate("dense", 7)])
    checked = 0
    for t in range(80):
        phys = scripted_action(env.batch, env.state, CFG)
        if t % 20 == 19:
            scene = scene_from_state(env.batch, env.state, 0, CFG)
            nominal = normalize_action(phys, env.stepper.low, env.stepper.high)[0].double().numpy()
            for i, p in build_problems(scene, nominal).items():
                _same_problem(p, build_problem(scene, i, nominal[i]))
                checked += 1
        env.step(phys)
    assert checked > 20


@st.composite
def polygons(draw):
    """Random rows over a box: a vehicle's 2D box, or a robot's (steering fixed at 0)."""
    vehicle = draw(st.booleans())
    m = draw(st.integers(1, 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    ang = rng.uniform(-math.pi, math.pi, m)
    a = np.stack((np.cos(ang), np.sin(ang)), -1)
    b = rng.uniform(-1.5, 1.0, m)
    lo = np.array([rng.uniform(-1, 0), -1.0 if vehicle else 0.0])
    hi = np.array([rng.uniform(0, 1), 1.0 if vehicle else 0.0])
    return a, b, lo, hi


@settings(max_examples=400, deadline=None)
@given(polygons())
def test_feasibility_presolve_matches_an_lp(case):
    """hard_feasible decides {lo <= u <= hi, A u >= b} as the LP min t s.t. A u + t >= b does."""
    from scipy.optimize import linprog

    from controllers.cbf import CBFProblem, hard_feasible

    a, b, lo, hi = case
    p = CBFProblem(np.zeros(2), a, b, np.zeros((len(b), 3), int), lo, hi, bool(hi[1] > lo[1]))
    # Variables (u_a, u_d, t): minimise t subject to -A u - t <= -b and the box.
    res = linprog(
        [0.0, 0.0, 1.0],
        A_ub=np.concatenate((-a, -np.ones((len(b), 1))), 1),
        b_ub=-b,
        bounds=[(lo[0], hi[0]), (lo[1], hi[1]), (None, None)],
        method="highs",
    )
    assert res.status == 0
    t_min = res.x[2]  # the least uniform violation any point of the box has
    if abs(t_min) > 1e-6:
        assert hard_feasible(p) == (t_min < 0), t_min


def test_compiled_osqp_path_equals_the_wrapper():
    """Calling OSQP's compiled solver directly gives the Python wrapper's answers, iteration for iteration."""
    from controllers.cbf import _Solver

    rng = np.random.default_rng(3)
    fast, slow = _Solver(CBFConfig(), 46), _Solver(CBFConfig(), 46, fast=False)
    assert fast._ext is not None and slow._ext is None
    for k in range(40):
        scene = make_scene(
            [
                dict(kind="vehicle", x=0.0, y=-1.75, heading=0.0, speed=6.0 + 0.1 * k),
                dict(kind="robot", x=12.0 - 0.2 * k, y=-1.75 + rng.uniform(-2, 2), heading=math.pi / 2, speed=1.0),
            ]
        )
        p = build_problem(scene, 0, rng.uniform(-1, 1, 2))
        for slack_free in (False, True):
            x, y = fast.solve(p, slack_free), slow.solve(p, slack_free)
            assert (x.status_val, x.iter, x.status_polish) == (y.status_val, y.iter, y.status_polish)
            assert np.array_equal(x.x, y.x)
