"""Sampled NMPC: a hand-solved optimum, multi-start, the FCL re-check, the fixed-first-action mode."""

from __future__ import annotations

import math
from dataclasses import replace as nmpc_replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from controllers.nmpc import (
    IMPROVE_TOL,
    NMPCConfig,
    _built,
    _states_of,
    _sym_model,
    default_starts,
    disc_count,
    improve_with,
    problem_from_scene,
    safe_continuation,
    second_pass_starts,
    solve_multistart,
    solve_start,
)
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


@pytest.mark.parametrize("solver", ["ipopt", "fatrop"])
def test_head_on_first_action_matches_hand_optimum(solver):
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
    cfg = NMPCConfig(horizon=10, rho=0.0, margin_m=0.05, solver=solver)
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


def test_an_nlp_of_the_problems_own_disc_count_solves_the_padded_problem():
    # Discs parked far away (as a larger NLP takes them) change nothing but the solve time.
    assert [disc_count(n, NMPCConfig()) for n in (0, 1, 7, 48)] == [1, 1, 7, 48]
    with pytest.raises(ValueError, match="max_obstacle_discs"):
        disc_count(49, NMPCConfig())
    scene, nominal = dense_state(3, 60)
    cfg = NMPCConfig(horizon=10)
    compared = 0
    for i in np.nonzero(scene.active)[0][:6]:
        nb = scene.neighbours(int(i), 25.0, 4)
        p = problem_from_scene(scene, int(i), nominal[i], cv_prediction(scene, nb, cfg.horizon))
        n = p.obstacles_r.size
        if not 0 < n <= cfg.max_obstacle_discs - 8:
            continue
        rec, out = solve_start(p, p.nominal, cfg, "nominal")
        assert out["m"] == n
        gu = np.repeat(np.asarray(p.nominal, float)[None], cfg.horizon, 0)
        padded = _built(p.is_vehicle, cfg, p.sim_cfg, False, False, n + 8).solve(p, gu, _states_of(p, gu))
        assert padded["success"] == out["success"]
        if out["success"]:
            np.testing.assert_allclose(padded["controls"], out["controls"], atol=1e-5)
            compared += 1
    assert compared >= 3


def test_fatrop_solves_the_same_nlp_as_ipopt():
    """The stage-ordered NLP Fatrop takes (``_StagedBuilt``) has IPOPT's optimum: cold, warm from the previous
    step's solution, and with the first action fixed, for both classes on dense-traffic problems. After full
    braking the optimum holds the later inputs at their bound -1 with no curvature across it, so both interior
    points stop short of it by different amounts (7e-4 in u, 3 mm in x, objectives 3e-8 apart, Fatrop's lower):
    there only the first action and the objective are compared."""
    with pytest.raises(ValueError, match="solver"):
        NMPCConfig(solver="snopt")
    ipopt, fatrop = NMPCConfig(horizon=10), NMPCConfig(horizon=10, solver="fatrop")
    compared = {True: 0, False: 0}
    for seed in (3, 8):
        scene0, nominal0 = dense_state(seed, 59)
        scene, nominal = dense_state(seed, 60)
        for i in np.nonzero(scene.active & scene0.active)[0][:8]:
            i = int(i)
            runs = []
            for cfg in (ipopt, fatrop):
                nb = scene0.neighbours(i, 25.0, 4)
                p0 = problem_from_scene(scene0, i, nominal0[i], cv_prediction(scene0, nb, cfg.horizon))
                nb = scene.neighbours(i, 25.0, 4)
                p = problem_from_scene(scene, i, nominal[i], cv_prediction(scene, nb, cfg.horizon))
                _, before = solve_start(p0, p0.nominal, cfg, "nominal")
                cold = solve_start(p, p.nominal, cfg, "nominal")
                warm = solve_start(p, p.nominal, cfg, "warm", warm_from=before)
                brake = solve_start(p, p.nominal, cfg, "brake", u0=np.array([-1.0, 0.0]))
                runs.append((cold, warm, brake))
            for kind, (ri, oi), (rf, of) in zip(("cold", "warm", "brake"), runs[0], runs[1], strict=True):
                assert rf.feasible == ri.feasible, (seed, i, kind)
                if ri.feasible:
                    np.testing.assert_allclose(of["controls"][0], oi["controls"][0], atol=1e-4)
                    assert rf.objective == pytest.approx(ri.objective, rel=1e-5, abs=1e-7)  # tol 1e-8 on KKT
                    if kind != "brake":
                        np.testing.assert_allclose(of["states"], oi["states"], atol=1e-3)
            compared[bool(scene.is_vehicle[i])] += runs[0][0][0].feasible
    assert min(compared.values()) >= 2, compared


def test_a_warm_start_from_the_other_solver_keeps_the_solution_and_drops_the_multipliers():
    """The two layouts order their rows differently, so multipliers from one solver's NLP mean nothing in the
    other's; a warm start across solvers shifts the solution and starts the multipliers afresh, which solves the
    problem as a cold start from that guess does."""
    scene0, nominal0 = dense_state(3, 59)
    scene, nominal = dense_state(3, 60)
    done = 0
    for i in np.nonzero(scene.active & scene0.active)[0][:4]:
        i = int(i)
        for first, second in (("fatrop", "ipopt"), ("ipopt", "fatrop")):
            a, b = NMPCConfig(horizon=10, solver=first), NMPCConfig(horizon=10, solver=second)
            p0 = problem_from_scene(scene0, i, nominal0[i], cv_prediction(scene0, scene0.neighbours(i, 25.0, 4), 10))
            p = problem_from_scene(scene, i, nominal[i], cv_prediction(scene, scene.neighbours(i, 25.0, 4), 10))
            r0, before = solve_start(p0, p0.nominal, a, "nominal")
            if not r0.feasible:
                continue
            assert before["solver"] == first
            rec, out = solve_start(p, p.nominal, b, "warm", warm_from=before)
            done += 1
            assert out["solver"] == second
            same = solve_start(p, p.nominal, b, "warm", warm_from={**before, "lam": None, "m": -1})
            assert rec.feasible == same[0].feasible and rec.iterations == same[0].iterations
            np.testing.assert_array_equal(out["controls"], same[1]["controls"])
    assert done >= 4


@pytest.mark.parametrize("fixed_first", [False, True])
def test_the_staged_nlp_has_the_same_rows_as_ipopts(fixed_first):
    """At any point on the model's trajectories the two NLP layouts give the same objective and the same
    inequality rows (disc pairs at every step and midpoint, road edges), up to their order."""
    scene, nominal = dense_state(3, 60)
    rng = np.random.default_rng(0)
    kinds = {True: 0, False: 0}
    for i in np.nonzero(scene.active)[0]:
        i = int(i)
        veh = bool(scene.is_vehicle[i])
        p = problem_from_scene(scene, i, nominal[i], cv_prediction(scene, scene.neighbours(i, 25.0, 4), 10))
        if kinds[veh] == 2 or p.obstacles_r.size == 0:
            continue
        kinds[veh] += 1
        m = disc_count(p.obstacles_r.size, NMPCConfig())
        a = _built(veh, NMPCConfig(), p.sim_cfg, fixed_first, False, m)
        b = _built(veh, NMPCConfig(solver="fatrop"), p.sim_cfg, fixed_first, False, m)
        step = _sym_model(veh, p.sim_cfg)[2]
        for _ in range(3):
            u = rng.uniform(-1, 1, (10, 2))
            x = [p.x0]  # the NLP's own model, without the simulator's speed clamp
            for k in range(10):
                x.append(np.asarray(step(x[-1], u[k, : 2 if veh else 1])).ravel())
            x = np.array(x)
            u0 = u[0] if fixed_first else None
            values = []
            for built in (a, b):
                z, par = built.point(p, u, x, u0)
                g = np.asarray(built.solver.get_function("nlp_g")(z, par)).ravel()
                f = float(built.solver.get_function("nlp_f")(z, par))
                ineq = built.lbg < built.ubg
                assert np.abs(g[~ineq]).max() < 1e-9  # dynamics, initial state, fixed first action
                groups = {}
                for lo, hi, v in zip(built.lbg[ineq], built.ubg[ineq], g[ineq], strict=True):
                    groups.setdefault((lo, hi), []).append(v)
                values.append((f, {k: np.sort(v) for k, v in groups.items()}))
            (fa, ga), (fb, gb) = values
            assert fb == pytest.approx(fa, rel=1e-12, abs=1e-15)
            assert ga.keys() == gb.keys() and len(ga) == (2 if veh else 1)
            for key in ga:
                np.testing.assert_allclose(gb[key], ga[key], rtol=0, atol=1e-8)
        # the same variable bounds: inputs in [-1, 1] and speeds after the first in [0, v_max]; the staged
        # layout also fixes the initial state and its "previous input" (and, with fixed_first, u_0) by bounds
        lb, ub = b.bounds(p, u0)
        for ipopt_side, staged_side in ((a.lbx, lb), (a.ubx, ub)):
            ua, xa = a.unpack(ipopt_side)
            ub_, xb = b.unpack(staged_side)
            np.testing.assert_array_equal(xb[1:], xa[1:])
            np.testing.assert_array_equal(xb[0], p.x0)
            np.testing.assert_array_equal(ub_[1:], ua[1:])
            np.testing.assert_array_equal(ub_[0], u0[: b.nu] if fixed_first else ua[0])
    assert kinds == {True: 2, False: 2}


def test_a_multistart_through_both_solvers_keeps_the_best_of_either():
    scene, nominal = dense_state(8, 60)
    both, checked = NMPCConfig(solver="ipopt+fatrop"), 0
    for i in np.nonzero(scene.active)[0][:6]:
        i = int(i)
        p = problem_from_scene(scene, i, nominal[i], cv_prediction(scene, scene.neighbours(i, 25.0, 4), 10))
        starts = default_starts(p, both)
        res = solve_multistart(p, both, starts, fcl=False)
        assert [s.name for s in res.starts] == [f"{n}:{sv}" for n in starts for sv in ("ipopt", "fatrop")]
        alone = [solve_multistart(p, NMPCConfig(solver=sv), starts, fcl=False) for sv in ("ipopt", "fatrop")]
        assert res.feasible == any(r.feasible for r in alone)
        if res.feasible:
            assert res.objective == min(r.objective for r in alone if r.feasible)
            checked += 1
    assert checked >= 3


def test_fixed_first_action_mode():
    """After full acceleration the robot of the head-on case cannot stop in time; after braking it can."""
    r = disc_cover((0.35, 0.3)).radius_m
    cfg = NMPCConfig(horizon=10, rho=0.0, margin_m=0.05)
    scene = head_on_case(0.35 + 2 * r + cfg.margin_m + 0.2)
    p = problem_from_scene(scene, 0, np.array([1.0, 0.0]), cv_prediction(scene, np.array([1]), cfg.horizon))
    assert not safe_continuation(p, np.array([1.0, 0.0]), cfg).feasible  # needs u0 <= 5/12
    ok = safe_continuation(p, np.array([0.3, 0.0]), cfg)
    assert ok.feasible and ok.action[0] == pytest.approx(0.3)


def test_the_wide_search_tries_a_second_pass_only_where_the_first_finds_nothing(monkeypatch):
    """The head-on case's robot after braking (safe): a first pass made to fail is followed by the second, which
    stops at its first feasible start when u_0 is fixed and runs every start when it is free."""
    import controllers.nmpc as nmpc

    r = disc_cover((0.35, 0.3)).radius_m
    cfg = NMPCConfig(horizon=10, rho=0.0, margin_m=0.05, wide_search=True)
    scene = head_on_case(0.35 + 2 * r + cfg.margin_m + 0.2)
    p = problem_from_scene(scene, 0, np.array([1.0, 0.0]), cv_prediction(scene, np.array([1]), cfg.horizon))
    real = nmpc.solve_start

    def first_pass_fails(p_, guess, cfg_, name="guess", u0=None, warm_from=None):
        rec, out = real(p_, guess, cfg_, name, u0=u0, warm_from=warm_from)
        return (rec if name.startswith("second:") else nmpc.replace(rec, feasible=False)), out

    monkeypatch.setattr(nmpc, "solve_start", first_pass_fails)
    second = second_pass_starts(p, np.array([0.3, 0.0]), cfg)
    assert len(second) == 1 + 5 + nmpc.SECOND_PASS_RANDOM  # a robot brakes straight
    fixed = safe_continuation(p, np.array([0.3, 0.0]), cfg)
    assert fixed.feasible and fixed.extra["second_pass"] and fixed.best_start.startswith("second:")
    assert len(fixed.starts) == 3 + 1  # three first-pass starts, then the second pass's first (braking) start
    free = solve_multistart(p, cfg, {"nominal": np.array([1.0, 0.0])})
    assert free.feasible and len(free.starts) == 1 + len(second)
    assert free.action[0] <= 5 / 12 + 1e-6
    assert not safe_continuation(p, np.array([0.3, 0.0]), nmpc.replace(cfg, wide_search=False)).feasible
    assert not safe_continuation(p, np.array([1.0, 0.0]), cfg).feasible  # needs u0 <= 5/12: no pass finds it
    monkeypatch.setattr(nmpc, "solve_start", real)
    plain = safe_continuation(p, np.array([0.3, 0.0]), cfg)
    assert plain.feasible and not plain.extra["second_pass"] and len(plain.starts) == 3


def test_a_cheaper_safe_continuation_and_the_free_solve_from_it_improve_the_mpc_answer():
    """The head-on case (rho = 0, optimum u_0 = 5/12, ``test_head_on_first_action_matches_hand_optimum``). A
    multi-start stuck at braking (the continuation after u_0 = -1 stands in for it) is beaten by the continuation
    after u_0 = 0.3, and the free solve from that plan reaches the optimum; an infeasible candidate adds nothing,
    a costlier one changes nothing, and an infeasible multi-start becomes feasible."""
    from controllers.scene import ACTION_WEIGHT

    r = disc_cover((0.35, 0.3)).radius_m
    cfg = NMPCConfig(horizon=10, rho=0.0, margin_m=0.05)
    scene = head_on_case(0.35 + 2 * r + cfg.margin_m + 0.2)
    p = problem_from_scene(scene, 0, np.array([1.0, 0.0]), cv_prediction(scene, np.array([1]), cfg.horizon))
    stuck = safe_continuation(p, np.array([-1.0, 0.0]), cfg, fcl=True)
    after_03 = safe_continuation(p, np.array([0.3, 0.0]), cfg)
    after_1 = safe_continuation(p, np.array([1.0, 0.0]), cfg)
    assert stuck.feasible and after_03.feasible and not after_1.feasible
    assert after_03.objective < stuck.objective
    better = improve_with(p, cfg, stuck, {"cbf": after_03, "nominal": after_1})
    assert better.extra["improved_by"] == better.best_start == "from_cbf"
    assert better.action[0] == pytest.approx(5 / 12, abs=1e-4)
    assert better.objective <= after_03.objective
    assert better.objective == pytest.approx(ACTION_WEIGHT[0] * (better.action[0] - 1.0) ** 2, abs=1e-9)
    assert better.fcl_clean and np.allclose(better.controls[0, 0], better.action[0])
    names = [s.name for s in better.starts]
    assert names[len(stuck.starts) :] == ["after_cbf", "from_cbf"]
    same = improve_with(p, cfg, better, {"brake": stuck})
    assert same.extra["improved_by"] is None and same.best_start == "from_cbf"
    assert np.array_equal(same.action, better.action) and len(same.starts) == len(better.starts) + 2

    # A candidate cheaper by no more than the solvers' noise leaves the answer as it was.
    def costing(res, objective):
        starts = tuple(nmpc_replace(s, objective=objective) if s.name == res.best_start else s for s in res.starts)
        return nmpc_replace(res, objective=objective, starts=starts)

    noise = improve_with(p, cfg, better, {"cbf": costing(after_03, better.objective - IMPROVE_TOL / 10)})
    assert noise.extra["improved_by"] is None and noise.best_start == "from_cbf"
    gain = improve_with(p, cfg, better, {"cbf": costing(after_03, better.objective - IMPROVE_TOL * 10)})
    assert gain.extra["improved_by"] == gain.best_start == "after_cbf"
    rescued = improve_with(p, cfg, after_1, {"cbf": after_03})
    assert rescued.feasible and rescued.objective <= after_03.objective and not rescued.extra["second_pass"]
    assert improve_with(p, cfg, after_1, {"nominal": after_1}).feasible is False
    wide_only = nmpc_replace(after_03, extra={"second_pass": True})
    assert improve_with(p, cfg, after_1, {"cbf": wide_only}).extra["second_pass"]
    assert not improve_with(p, cfg, after_1, {"cbf": wide_only, "dmps": after_03}).extra["second_pass"]


def _lerp(p0: np.ndarray, p1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) poses interpolated as the FCL check does (``sim.fcl_check._lerp_pose``)."""
    from sim.fcl_check import _lerp_pose

    return np.array([_lerp_pose(p0, p1, float(x)) for x in f])


def _between_case(ego_kind, ego_speed, other_kind, other_speed, yaw, seed, bang_bang):
    """An ego under random (or bang-bang) controls and another agent turning at a constant rate at a constant
    speed (any prediction will do): the scene, the other's poses (H+1, 1, 3), the ego's poses (H+1, 3)."""
    from controllers.nmpc import _rollout
    from controllers.scene import Prediction

    rng = np.random.default_rng(seed)
    par = {"vehicle": CFG.vehicle, "robot": CFG.robot}
    ego = dict(kind=ego_kind, x=-20.0, y=-5.25, heading=0.0, speed=ego_speed * par[ego_kind].speed_max_mps)
    if ego_kind == "robot":
        ego.update(x=-4.0, y=-9.0, heading=math.pi / 2, s=2.0)
    else:
        ego["steer"] = 0.0
    other = dict(kind=other_kind, x=-10.0, y=-1.75, heading=math.pi, speed=0.0)
    scene = scene_from_agents([ego, other], CFG)
    horizon = 8
    k = np.arange(horizon + 1)
    v_o, hd = other_speed * par[other_kind].speed_max_mps, math.pi + yaw * k
    step = np.cumsum(np.r_[0.0, np.full(horizon, v_o * CFG.dt_s)])
    poses = np.stack((other["x"] + step * np.cos(hd), other["y"] + step * np.sin(hd), hd), -1)[:, None]
    controls = rng.uniform(-1, 1, (horizon, 2))
    if bang_bang:  # full acceleration and full steering, where the bounds are tightest
        controls = np.sign(controls)
    p = problem_from_scene(
        scene, 0, np.array([1.0, 0.0]), Prediction(np.array([1]), poses, scene.half_extent_m[1:], "replay")
    )
    ego_poses, _ = _rollout(p, controls)  # the obstacles do not enter the rollout
    return scene, poses, ego_poses


def _assert_between_bounds(scene, poses: np.ndarray, ego_poses: np.ndarray) -> None:
    """Between every two constrained instants, every ego-obstacle disc pair on the interpolated motion keeps at
    least sqrt(D^2 - (chord / 2)^2) - sag, D the smaller of its distances at the two instants."""
    from controllers.nmpc import between_samples, disc_centres
    from controllers.scene import Prediction

    cfg = NMPCConfig(horizon=len(ego_poses) - 1)
    p = problem_from_scene(
        scene, 0, np.array([1.0, 0.0]), Prediction(np.array([1]), poses, scene.half_extent_m[1:], "replay")
    )
    chord, sag = between_samples(p, cfg)
    own, obs = disc_cover(p.half_extent_m), disc_cover(scene.half_extent_m[1])
    f = np.linspace(0.0, 1.0, 65)
    for t in range(cfg.horizon):
        e = disc_centres(_lerp(ego_poses[t], ego_poses[t + 1], f), own.offsets_m)  # (F, n, 2)
        o = disc_centres(_lerp(poses[t, 0], poses[t + 1, 0], f), obs.offsets_m)  # (F, m, 2)
        c = p.obstacles_xy[t : t + 2]  # the obstacle's disc centres at the two steps
        o_samples = {0: c[0], 32: 0.5 * (c[0] + c[1]), 64: c[1]}  # what the NLP constrains
        for a, b in ((0, 32), (32, 64)):
            d_a = np.linalg.norm(e[a][:, None] - o_samples[a][None], axis=-1)  # (n, m)
            d_b = np.linalg.norm(e[b][:, None] - o_samples[b][None], axis=-1)
            dense = np.linalg.norm(e[a : b + 1, :, None] - o[a : b + 1, None], axis=-1).min(0)
            ends = np.minimum(d_a, d_b)
            lower = np.sqrt(np.maximum(ends**2 - (0.5 * chord) ** 2, 0.0)) - sag
            assert np.all(dense >= lower - 1e-9), (t, a, dense, lower)


MOTION = (
    st.sampled_from(["vehicle", "robot"]),
    st.floats(0.0, 1.0),
    st.sampled_from(["vehicle", "robot"]),
    st.floats(0.0, 1.0),
    st.floats(-0.3, 0.3),
    st.integers(0, 2**31 - 1),
    st.booleans(),
)


@settings(max_examples=60, deadline=None)
@given(*MOTION)
def test_between_sample_bounds_hold_on_the_interpolated_motion(
    ego_kind, ego_speed, other_kind, other_speed, yaw, seed, bang_bang
):
    """``between_samples``'s chord and sag bound the relative motion of every disc pair between two
    constrained instants, on any inputs the ego may take and on the motion FCL checks (poses interpolated
    linearly): the distance there never falls below the bound that ``sample_distance`` relies on."""
    scene, poses, ego_poses = _between_case(ego_kind, ego_speed, other_kind, other_speed, yaw, seed, bang_bang)
    _assert_between_bounds(scene, poses, ego_poses)


@settings(max_examples=60, deadline=None)
@given(
    *MOTION,
    st.integers(0, 7),
    st.floats(0.0, 1.0),
    st.floats(-math.pi, math.pi),
    st.floats(0.2, 3.0),
)
# Tight spots that random draws seldom reach: a vehicle at full speed and full steering passes a parked agent
# beside the middle of a chord, where the ego's turn adds to how far its front disc moves (each of these fails
# when the turn's share of the chord is left out of ``_ego_between``).
@example("vehicle", 1.0, "vehicle", 0.0, 0.0, 415597316, True, 5, 0.25, math.pi / 2, 0.36478147363379704)
@example("vehicle", 1.0, "robot", 0.0, 0.0, 143082649, True, 2, 0.25, -math.pi / 2, 1.304298534546398)
@example("vehicle", 1.0, "robot", 0.0, 0.0, 1035007762, True, 6, 0.25, -math.pi / 2, 0.9430170580594197)
def test_between_sample_bounds_hold_beside_the_ego_path(
    ego_kind, ego_speed, other_kind, other_speed, yaw, seed, bang_bang, t, f, bearing, gap
):
    """The same bound with the other agent's centre placed ``gap`` from the ego's front disc, at ``bearing`` from
    the ego's heading, at a drawn moment between two steps: passing pairs, where the chord term is tight (drawn
    far apart, most pairs never pass)."""
    from controllers.nmpc import disc_centres
    from sim.fcl_check import _lerp_pose

    scene, poses, ego_poses = _between_case(ego_kind, ego_speed, other_kind, other_speed, yaw, seed, bang_bang)
    front = disc_cover(scene.half_extent_m[0]).offsets_m.max(keepdims=True)
    pose = np.array([_lerp_pose(ego_poses[t], ego_poses[t + 1], f)])
    anchor = disc_centres(pose, front)[0, 0]
    here = np.array(_lerp_pose(poses[t, 0], poses[t + 1, 0], f)[:2])
    poses = poses.copy()
    side = pose[0, 2] + bearing  # bearing from the ego's heading
    poses[:, 0, :2] += anchor + gap * np.array([math.cos(side), math.sin(side)]) - here
    _assert_between_bounds(scene, poses, ego_poses)


def _ego_share_motion(ego_kind: str, ego_speed: float, seed: int, bang_bang: bool, steady=None):
    """The ego's own motion between constrained instants against ``_ego_between``'s shares: per instant, the
    largest chord of any disc centre's path, the largest distance of that path from its chord, and the shares."""
    from controllers.nmpc import _ego_between, _rollout, disc_centres

    scene, _, ego_poses = _between_case(ego_kind, ego_speed, "robot", 0.0, 0.0, seed, bang_bang)
    cfg = NMPCConfig(horizon=len(ego_poses) - 1)
    veh = ego_kind == "vehicle"
    if steady is not None:  # the same control at every step
        p = problem_from_scene(scene, 0, np.array([1.0, 0.0]), cv_prediction(scene, np.array([1]), cfg.horizon))
        ego_poses, _ = _rollout(p, np.tile(steady, (cfg.horizon, 1)))
    chord_share, sag_share = _ego_between(veh, float(scene.speed_mps[0]), scene.half_extent_m[0], CFG, cfg)
    offsets = disc_cover(scene.half_extent_m[0]).offsets_m
    f = np.linspace(0.0, 1.0, 129)
    chord, sag = 0.0, 0.0
    for t in range(cfg.horizon):
        e = disc_centres(_lerp(ego_poses[t], ego_poses[t + 1], f), offsets)  # (F, n, 2)
        for a, b in ((0, 64), (64, 128)):
            for k in range(len(offsets)):
                path, c0, c1 = e[a : b + 1, k], e[a, k], e[b, k]
                d = c1 - c0
                s = np.clip((path - c0) @ d / max(float(d @ d), 1e-300), 0.0, 1.0)
                chord = max(chord, float(np.linalg.norm(d)))
                sag = max(sag, float(np.linalg.norm(path - c0 - s[:, None] * d, axis=1).max()))
    return chord, sag, chord_share, sag_share


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["vehicle", "robot"]), st.floats(0.0, 1.0), st.integers(0, 2**31 - 1), st.booleans())
def test_the_egos_shares_bound_its_own_disc_paths(ego_kind, ego_speed, seed, bang_bang):
    """Each share of ``_ego_between`` holds alone on the ego's interpolated motion: no disc centre's path between
    two constrained instants has a longer chord than the chord share or leaves that chord by more than the sag
    share. (The combined bound's tests cannot bite the sag share: the chord share's slack covers it there.)"""
    chord, sag, chord_share, sag_share = _ego_share_motion(ego_kind, ego_speed, seed, bang_bang)
    assert chord <= chord_share + 1e-9
    assert sag <= sag_share + 1e-9


@pytest.mark.parametrize("steer", [1.0, -1.0])
def test_a_vehicle_at_full_speed_and_steering_leaves_its_chords_by_most_of_the_sag_share(steer):
    """The sag share is not vacuous: a vehicle at full speed and full steering moves its discs off their chords
    by more than half of it (0.63 measured), so a bound without it would not hold on the ego's own paths."""
    chord, sag, chord_share, sag_share = _ego_share_motion("vehicle", 1.0, 0, False, steady=[1.0, steer])
    assert sag_share > 0.0
    assert 0.5 * sag_share < sag <= sag_share + 1e-9
    assert 0.5 * chord_share < chord <= chord_share + 1e-9
