"""Sampled nonlinear MPC (CasADi Opti + IPOPT): the reference "optimal safe action".

For one ego agent, with normalised inputs u_k (vehicles: acceleration and steering; robots:
acceleration) over k = 0..H-1:

    min  (u_0 - a_nom)^T W (u_0 - a_nom) + rho * sum_{k=1}^{H-1} |u_k - u_{k-1}|^2
    s.t. x_{k+1} = F(x_k, u_k)                 the simulator's own discrete model (sim/dynamics.py)
         0 <= v_k <= v_max,  -1 <= u_k <= 1
         |c_d(x_k) - o_m,k|^2 >= (r_d + r_m + margin)^2   for every ego disc d, obstacle disc m, k >= 1
         |y of c_d(x_k)| <= 7 - r_d                        (vehicles: road edges)
         u_0 = u_fixed                                    (only in the fixed-first-action mode)

F is the midpoint kinematic bicycle for vehicles and s' = v along the corridor for robots; the
simulator's speed clamp becomes the bound 0 <= v <= v_max, which describes the same reachable
trajectories. Obstacles are the disc covers (controllers/scene.py) of the other agents along given
predicted poses (constant velocity or replayed). Each problem is built once per (class, H, mode,
obstacle-disc count) and re-solved with new parameters. Multi-start (``solve_multistart``) runs IPOPT from several
initial guesses; the best feasible solution, re-checked independently against the exact model
and then with FCL on exact boxes, is the MPC-optimal safe action. IPOPT is the reference solver;
``NMPCConfig.solver = "fatrop"`` solves the same NLP, laid out stage by stage, with Fatrop (``_StagedBuilt``).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np
import torch

from controllers.scene import ACTION_WEIGHT, Prediction, Scene, accel_map, cv_prediction, disc_cover
from sim.config import SimConfig
from sim.dynamics import path_step, vehicle_step
from sim.fcl_check import check_trajectory
from sim.map import ROAD_EDGE_Y_M

SOLVERS = ("ipopt", "fatrop", "ipopt+fatrop")


@dataclass(frozen=True)
class NMPCConfig:
    """Settings of the sampled NMPC."""

    horizon: int = 10
    """Steps of dt (10 is DMPS's horizon; 30 is the long reference)."""
    rho: float = 0.1
    """Weight of the input smoothness term."""
    margin_m: float = 0.05
    """Clearance added to the sum of disc radii, m."""
    max_obstacle_discs: int = 48
    """Most obstacle discs one NLP takes. An NLP is built for each disc count a problem has (``disc_count``):
    a disc parked far away to fill a larger one would still add its inactive constraints to every IPOPT
    iteration's linear system."""
    feasibility_tol: float = 1e-5
    """Largest constraint violation (m^2 for discs, m for the road) of a solution called feasible."""
    max_iter: int = 300
    midpoints: bool = True
    """Also constrain the discs at the midpoint of every step (module doc of ``_Built``)."""
    swept_bound: bool = True
    """Raise the distance the discs keep at the constrained instants so that they cannot meet between
    them either (``sample_distance``)."""
    random_starts: int = 2
    """Random initial guesses in addition to the named ones."""
    seed: int = 0
    solver: str = "ipopt"
    """``"ipopt"`` (the reference: IPOPT with MUMPS) or ``"fatrop"``: the same NLP in stage order, solved by
    Fatrop's interior point, whose Riccati recursion exploits the horizon's structure (``_StagedBuilt``).
    ``"ipopt+fatrop"``: a multi-start (``solve_multistart``, hence ``safe_continuation``) runs every start
    through both, so that a safe solution either finds counts; a single start (``solve_start``) uses IPOPT.
    Each solver's feasible answers are re-checked by the exact model, but an infeasible one proves nothing,
    and IPOPT and Fatrop miss different ones (docs/RESULTS.md)."""
    wide_search: bool = False
    """Where no start of a multi-start (``solve_multistart``, hence ``safe_continuation``) is feasible, try a
    second pass of ``SECOND_PASS_RANDOM`` random and a sweep of braking starts (``second_pass_starts``), stopping
    at the first feasible one when the first action is fixed. It makes "no safe action" and "unsafe" verdicts
    (still upper bounds) costlier to reach, and costs nothing where the first pass succeeds."""

    @property
    def instants_per_step(self) -> int:
        """Constrained instants per step: the step's end, and its midpoint with ``midpoints``."""
        return 2 if self.midpoints else 1

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError("NMPCConfig.horizon must be >= 1")
        if self.rho < 0 or self.margin_m < 0:
            raise ValueError("NMPCConfig.rho and margin_m must be >= 0")
        if self.max_obstacle_discs < 1 or self.max_iter < 1 or self.random_starts < 0:
            raise ValueError("NMPCConfig.max_obstacle_discs, max_iter must be >= 1, random_starts >= 0")
        if self.solver not in SOLVERS:
            raise ValueError(f"NMPCConfig.solver must be one of {SOLVERS}, got {self.solver!r}")


@dataclass(frozen=True)
class MPCProblem:
    """One ego agent's NMPC instance (inputs in normalised units)."""

    is_vehicle: bool
    x0: np.ndarray
    """Vehicles: (x, y, heading, speed); robots: (s, speed)."""
    nominal: np.ndarray
    """(2,) nominal action (robots: second component ignored)."""
    obstacles_xy: np.ndarray
    """(H + 1, M, 2) obstacle disc centres."""
    obstacles_r: np.ndarray
    """(M,) their radii."""
    half_extent_m: np.ndarray
    """(2,) the ego's box."""
    route: tuple[float, float, float]
    """Robots: entry x, entry y, heading of the corridor; vehicles: unused."""
    prediction: Prediction
    """The obstacles' predicted poses (for the FCL re-check)."""
    sim_cfg: SimConfig
    obstacles_step_m: np.ndarray
    """(M,) the largest distance a disc centre moves in one predicted step (steps to or from a parked pose
    left out)."""
    obstacles_sag_m: np.ndarray
    """(M,) the largest distance of a disc centre, moving with its box's interpolated pose, from the chord
    of its step: offset * (1 - cos(heading change / 2))."""


PARKED_ABS_M = 1e3
"""A predicted pose this far out is parked: off the map (the FCL re-check's rule too)."""


def disc_centres(poses: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(K, n, 2) centres of a disc cover's discs (``offsets`` along the heading) at poses (K, 3)."""
    e = np.stack((np.cos(poses[:, 2]), np.sin(poses[:, 2])), -1)
    return poses[:, None, :2] + offsets[None, :, None] * e[:, None, :]


def _disc_motion(poses: np.ndarray, offsets: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n,) step and sag bounds (``MPCProblem.obstacles_step_m``) of one predicted agent's discs: poses (H+1, 3),
    the discs' ``offsets`` and their centres ``c`` (H+1, n, 2)."""
    if len(poses) < 2:
        return np.zeros(len(offsets)), np.zeros(len(offsets))
    on = np.abs(poses[:, 0]) < PARKED_ABS_M
    both = on[:-1] & on[1:]
    if not both.any():
        return np.zeros(len(offsets)), np.zeros(len(offsets))
    step = np.hypot(*(c[1:] - c[:-1]).transpose(2, 0, 1))[both].max(0)
    turn = np.abs(np.remainder(poses[1:, 2] - poses[:-1, 2] + np.pi, 2 * np.pi) - np.pi)[both].max()
    return step, np.abs(offsets) * (1.0 - math.cos(0.5 * turn))


def problem_from_scene(scene: Scene, i: int, nominal, prediction: Prediction) -> MPCProblem:
    """The NMPC problem of agent ``i`` given the other agents' predicted poses."""
    h = prediction.poses.shape[0] - 1
    xy, rr, steps, sags = [], [], [], []
    for m in range(len(prediction.agents)):
        cov = disc_cover(prediction.half_extent_m[m])
        xy.append(disc_centres(prediction.poses[:, m], cov.offsets_m))
        rr.append(np.full(len(cov.offsets_m), cov.radius_m))
        step, sag = _disc_motion(prediction.poses[:, m], cov.offsets_m, xy[-1])
        steps.append(step)
        sags.append(sag)
    obs_xy = np.concatenate(xy, 1) if xy else np.zeros((h + 1, 0, 2))
    obs_r = np.concatenate(rr) if rr else np.zeros(0)
    veh = bool(scene.is_vehicle[i])
    if veh:
        x0 = np.array([*scene.pos_m[i], scene.heading_rad[i], scene.speed_mps[i]])
        route = (0.0, 0.0, 0.0)
    else:
        x0 = np.array([scene.s_m[i], scene.speed_mps[i]])
        route = (*scene.entry_xy_m[i], scene.route_heading_rad[i])
    return MPCProblem(
        veh,
        x0,
        np.asarray(nominal, float),
        obs_xy,
        obs_r,
        scene.half_extent_m[i],
        route,
        prediction,
        scene.cfg,
        np.concatenate(steps) if steps else np.zeros(0),
        np.concatenate(sags) if sags else np.zeros(0),
    )


def sample_distance(p: MPCProblem, cfg: NMPCConfig) -> np.ndarray:
    """(M,) the distance every ego disc centre keeps from each obstacle disc centre at the constrained
    instants (each step, and each midpoint with ``cfg.midpoints``).

    The radii plus ``cfg.margin_m``, raised by ``cfg.swept_bound`` so that the covers cannot meet between
    two instants either, on the motion the FCL check assumes (poses interpolated linearly, heading
    included). Between two instants the relative position of two disc centres moves along a path within
    ``sag`` of a chord of length ``c``: both ends at distance D keep every point of the chord at least
    sqrt(D^2 - (c/2)^2) from the other centre, and the path at least that less ``sag``, so
    D^2 >= (r_ego + r_m + sag)^2 + (c/2)^2 keeps the discs apart. The ego's share is bounded by its
    fastest reachable speed over the horizon and, for vehicles, the yaw rate at full steering at that speed;
    the obstacle's is taken from its prediction. A sampled problem without this bound let a vehicle at
    12 m/s clip a robot between the midpoint and the next step (tests/test_mpc_shield.py, seed 4513).
    """
    cov = disc_cover(p.half_extent_m)
    touch = cov.radius_m + p.obstacles_r
    need = touch + cfg.margin_m
    if not cfg.swept_bound or not p.obstacles_r.size:
        return need
    chord, sag = between_samples(p, cfg)
    return np.maximum(need, np.sqrt((touch + sag) ** 2 + (0.5 * chord) ** 2))


def between_samples(p: MPCProblem, cfg: NMPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """(M,) bounds, between two consecutive constrained instants, on the chord and on the sag (distance of
    the path from that chord) of the relative position of any ego disc centre and each obstacle disc centre
    (``sample_distance``)."""
    speed = float(p.x0[3] if p.is_vehicle else p.x0[1])
    chord, sag = _ego_between(p.is_vehicle, speed, p.half_extent_m, p.sim_cfg, cfg)
    return chord + p.obstacles_step_m / cfg.instants_per_step, sag + p.obstacles_sag_m


def _ego_between(is_vehicle: bool, speed: float, half_extent_m, sc: SimConfig, cfg: NMPCConfig) -> tuple[float, float]:
    """The ego's share of ``between_samples``: its fastest reachable speed over the horizon and, for vehicles,
    the yaw rate at full steering at that speed bound how far and how curved its disc centres move."""
    dt, n = sc.dt_s, cfg.instants_per_step
    par = sc.vehicle if is_vehicle else sc.robot
    v = min(par.speed_max_mps, max(speed, 0.0) + par.accel_max_mps2 * cfg.horizon * dt)
    reach = float(np.max(np.abs(disc_cover(half_extent_m).offsets_m)))
    if is_vehicle:
        beta = math.atan(0.5 * math.tan(sc.vehicle.steer_max_rad))
        turn = v * dt * math.sin(beta) / (0.5 * sc.vehicle.wheelbase_m)  # heading change of one step
    else:
        turn = 0.0
    return (v * dt + reach * turn) / n, reach * (1.0 - math.cos(0.5 * turn / n))


def relevant_agents(scene: Scene, i: int, prediction: Prediction, cfg: NMPCConfig = NMPCConfig()) -> np.ndarray:
    """The agents of ``prediction`` that agent ``i`` could touch within the horizon.

    Agent i cannot move farther than ``v_max * t`` by time t, so an agent whose every disc stays
    farther than that, plus both cover extents and the most a sample distance exceeds the radii
    (the margin, or with ``cfg.swept_bound`` sag + chord / 2 where that is more), from i's start at
    every predicted step can be left out of the NLP without changing its solution. (Conservative:
    speed-capped reach, no dynamics.)
    """
    sc = scene.cfg
    veh = bool(scene.is_vehicle[i])
    v_max = sc.vehicle.speed_max_mps if veh else sc.robot.speed_max_mps
    own = disc_cover(scene.half_extent_m[i])
    own_extent = float(np.max(np.abs(own.offsets_m))) + own.radius_m
    h = prediction.poses.shape[0] - 1
    reach = v_max * np.arange(h + 1) * sc.dt_s + own_extent  # (H + 1,)
    chord_e, sag_e = _ego_between(veh, float(scene.speed_mps[i]), scene.half_extent_m[i], sc, cfg)
    keep = []
    for m in range(len(prediction.agents)):
        cov = disc_cover(prediction.half_extent_m[m])
        extent = float(np.max(np.abs(cov.offsets_m))) + cov.radius_m
        slack = cfg.margin_m
        if cfg.swept_bound:
            poses = prediction.poses[:, m]
            step, sag = _disc_motion(poses, cov.offsets_m, disc_centres(poses, cov.offsets_m))
            slack = max(slack, float(np.max(sag_e + sag + 0.5 * (chord_e + step / cfg.instants_per_step))))
        d = np.hypot(*(prediction.poses[:, m, :2] - scene.pos_m[i]).T)  # centre distance per step
        if np.any(d <= reach + extent + slack):
            keep.append(m)
    return np.asarray(keep, dtype=int)


def problem_for(
    scene: Scene, i: int, nominal, cfg: NMPCConfig = NMPCConfig(), prediction: Prediction | None = None
) -> MPCProblem:
    """Agent i's NMPC problem against every agent it could reach: constant-velocity predictions of
    all other active agents unless ``prediction`` is given, pruned by ``relevant_agents``."""
    if prediction is None:
        others = np.array([j for j in np.nonzero(scene.active)[0] if j != i], dtype=int)
        prediction = cv_prediction(scene, others, cfg.horizon)
    keep = relevant_agents(scene, i, prediction, cfg)
    pruned = Prediction(
        prediction.agents[keep], prediction.poses[:, keep], prediction.half_extent_m[keep], prediction.source
    )
    return problem_from_scene(scene, i, nominal, pruned)


@dataclass(frozen=True)
class StartRecord:
    """One IPOPT run of a multi-start."""

    name: str
    status: str
    """IPOPT's return status."""
    feasible: bool
    """Converged, and the exact-model re-check finds no violation above ``feasibility_tol``."""
    objective: float
    first_action: np.ndarray
    solve_ms: float
    iterations: int
    max_violation: float


@dataclass(frozen=True)
class MPCResult:
    """The NMPC's answer for one state (a record: actions, statuses, timing)."""

    action: np.ndarray | None
    """(2,) best feasible first action, normalised units (None if no start was feasible)."""
    feasible: bool
    objective: float
    best_start: str
    starts: tuple[StartRecord, ...]
    spread: float
    """Largest distance between the first actions of feasible starts (normalised units)."""
    solve_ms: float
    controls: np.ndarray | None
    """(H, 2) the best solution's inputs."""
    ego_poses: np.ndarray | None
    """(H + 1, 3) the ego's poses under the best inputs (exact model)."""
    fcl_clean: bool | None
    """The best trajectory against the predicted obstacles under FCL (exact boxes, discrete and
    swept); None without a feasible solution. False flags a disc-cover solution that FCL rejects."""
    fcl_contacts: int = 0
    extra: dict = field(default_factory=dict)


def _rollout(p: MPCProblem, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact simulator model under ``controls`` (H, 2) normalised: poses (H+1, 3) and speeds (H+1,)."""
    cfg = p.sim_cfg
    dt = cfg.dt_s
    h = len(controls)
    poses = np.zeros((h + 1, 3))
    speeds = np.zeros(h + 1)
    if p.is_vehicle:
        vc = cfg.vehicle
        mid, half = accel_map(vc)
        pos = torch.tensor(p.x0[:2], dtype=torch.float64)
        hd = torch.tensor(p.x0[2], dtype=torch.float64)
        v = torch.tensor(p.x0[3], dtype=torch.float64)
        poses[0] = p.x0[:3]
        speeds[0] = p.x0[3]
        for k in range(h):
            a = torch.tensor(mid + half * controls[k, 0], dtype=torch.float64)
            d = torch.tensor(vc.steer_max_rad * controls[k, 1], dtype=torch.float64)
            pos, hd, v = vehicle_step(pos, hd, v, a, d, vc.wheelbase_m, vc.speed_max_mps, dt)
            poses[k + 1] = [*pos.tolist(), float(hd)]
            speeds[k + 1] = float(v)
    else:
        rc = cfg.robot
        mid, half = accel_map(rc)
        ex, ey, hd = p.route
        s = torch.tensor(p.x0[0], dtype=torch.float64)
        v = torch.tensor(p.x0[1], dtype=torch.float64)
        speeds[0] = p.x0[1]
        poses[0] = [ex + p.x0[0] * math.cos(hd), ey + p.x0[0] * math.sin(hd), hd]
        for k in range(h):
            a = torch.tensor(mid + half * controls[k, 0], dtype=torch.float64)
            s, v = path_step(s, v, a, rc.speed_max_mps, dt)
            poses[k + 1] = [ex + float(s) * math.cos(hd), ey + float(s) * math.sin(hd), hd]
            speeds[k + 1] = float(v)
    return poses, speeds


def _violation(p: MPCProblem, controls: np.ndarray, cfg: NMPCConfig) -> tuple[float, np.ndarray]:
    """Largest constraint violation of ``controls`` under the exact model, and the poses."""
    poses, _ = _rollout(p, controls)
    cov = disc_cover(p.half_extent_m)
    discs = disc_centres(poses, cov.offsets_m)  # (H+1, n, 2)
    worst = 0.0
    if p.obstacles_r.size:
        need = sample_distance(p, cfg)[None, None, :] ** 2
        d2 = ((discs[1:, :, None, :] - p.obstacles_xy[1:, None, :, :]) ** 2).sum(-1)  # (H, n, M)
        worst = max(worst, float((need - d2).max()))
        if cfg.midpoints:
            mid_obs = 0.5 * (p.obstacles_xy[:-1] + p.obstacles_xy[1:])
            mid = disc_centres(0.5 * (poses[:-1] + poses[1:]), cov.offsets_m)
            d2m = ((mid[:, :, None, :] - mid_obs[: len(mid), None, :, :]) ** 2).sum(-1)
            worst = max(worst, float((need - d2m).max()))
    if p.is_vehicle:
        edge = ROAD_EDGE_Y_M - cov.radius_m
        worst = max(worst, float((np.abs(discs[1:, :, 1]) - edge).max()))
    worst = max(worst, float(np.abs(controls).max() - 1.0))
    return worst, poses


def _sym_model(is_vehicle: bool, sim_cfg: SimConfig):
    """``(half extent, top speed, step)`` of the ego's class, ``step(x, u)`` the simulator's discrete model as
    CasADi expressions (sim/dynamics.py): the midpoint kinematic bicycle, or a corridor's s and speed."""
    dt = sim_cfg.dt_s
    if is_vehicle:
        vc = sim_cfg.vehicle
        mid, hal = accel_map(vc)
        l_r = 0.5 * vc.wheelbase_m

        def step(state, u):
            x, y, psi, v = state[0], state[1], state[2], state[3]
            a = mid + hal * u[0]
            beta = ca.atan(0.5 * ca.tan(vc.steer_max_rad * u[1]))
            v1 = v + a * dt
            vm = 0.5 * (v + v1)
            psi1 = psi + vm / l_r * ca.sin(beta) * dt
            course = 0.5 * (psi + psi1) + beta
            return ca.vertcat(x + vm * dt * ca.cos(course), y + vm * dt * ca.sin(course), psi1, v1)

        return np.array([0.5 * vc.length_m, 0.5 * vc.width_m]), vc.speed_max_mps, step
    rc = sim_cfg.robot
    mid, hal = accel_map(rc)

    def step(state, u):
        s_, v = state[0], state[1]
        v1 = v + (mid + hal * u[0]) * dt
        return ca.vertcat(s_ + 0.5 * (v + v1) * dt, v1)

    return np.array([0.5 * rc.length_m, 0.5 * rc.width_m]), rc.speed_max_mps, step


def _sym_centres(is_vehicle: bool, offsets, state, route) -> list:
    """The ego's disc centres at ``state`` (robots: along the corridor ``route`` = entry x, y, heading)."""
    if is_vehicle:
        cx, cy, psi = state[0], state[1], state[2]
        return [(cx + o * ca.cos(psi), cy + o * ca.sin(psi)) for o in offsets]
    ex, ey, hd = route[0], route[1], route[2]
    return [(ex + (state[0] + o) * ca.cos(hd), ey + (state[0] + o) * ca.sin(hd)) for o in offsets]


class _Built:
    """One NLP (CasADi SX expressions, IPOPT through ``nlpsol``), built once per class, horizon,
    mode (first action fixed or free), start kind (cold or warm IPOPT options) and obstacle-disc count."""

    status_key = "return_status"  # the solver's stats entry a StartRecord's status is taken from

    def __init__(self, is_vehicle: bool, cfg: NMPCConfig, sim_cfg: SimConfig, fixed_first: bool, warm: bool, m: int):
        self.is_vehicle, self.cfg, self.fixed_first, self.warm = is_vehicle, cfg, fixed_first, warm
        h = cfg.horizon
        nu = 2 if is_vehicle else 1
        nx = 4 if is_vehicle else 2
        U = ca.SX.sym("U", nu, h)
        X = ca.SX.sym("X", nx, h + 1)
        p_x0, p_nom = ca.SX.sym("x0", nx), ca.SX.sym("nom", nu)
        p_obs = ca.SX.sym("obs", 2, (h + 1) * m)
        p_rsq = ca.SX.sym("rsq", 1, m)  # sample_distance^2 per obstacle disc
        p_route, p_u0 = ca.SX.sym("route", 3), ca.SX.sym("u0", nu)
        w = ACTION_WEIGHT[:nu]
        dev = U[:, 0] - p_nom
        obj = ca.sum1(w * dev**2)
        for k in range(1, h):
            obj += cfg.rho * ca.sumsqr(U[:, k] - U[:, k - 1])
        g, lbg, ubg = [X[:, 0] - p_x0], [np.zeros(nx)], [np.zeros(nx)]
        half, v_max, step = _sym_model(is_vehicle, sim_cfg)
        for k in range(h):
            g.append(X[:, k + 1] - step(X[:, k], U[:, k]))
            lbg.append(np.zeros(nx))
            ubg.append(np.zeros(nx))
        cov = disc_cover(half)
        self.cover = cov
        edge = ROAD_EDGE_Y_M - cov.radius_m

        def sym_disc_centres(state):
            return _sym_centres(is_vehicle, cov.offsets_m, state, p_route)

        for k in range(1, h + 1):
            ob = p_obs[:, k * m : (k + 1) * m]
            for cxd, cyd in sym_disc_centres(X[:, k]):
                g.append(((cxd - ob[0, :]) ** 2 + (cyd - ob[1, :]) ** 2 - p_rsq).T)
                lbg.append(np.zeros(m))
                ubg.append(np.full(m, np.inf))
                if is_vehicle:
                    g.append(cyd)
                    lbg.append(np.array([-edge]))
                    ubg.append(np.array([edge]))
        if cfg.midpoints:
            # Between samples: both sides at the step's midpoint (states and obstacle centres
            # averaged), so a fast pass between two clear samples is caught too.
            for k in range(h):
                ob = 0.5 * (p_obs[:, k * m : (k + 1) * m] + p_obs[:, (k + 1) * m : (k + 2) * m])
                for cxd, cyd in sym_disc_centres(0.5 * (X[:, k] + X[:, k + 1])):
                    g.append(((cxd - ob[0, :]) ** 2 + (cyd - ob[1, :]) ** 2 - p_rsq).T)
                    lbg.append(np.zeros(m))
                    ubg.append(np.full(m, np.inf))
        if fixed_first:
            g.append(U[:, 0] - p_u0)
            lbg.append(np.zeros(nu))
            ubg.append(np.zeros(nu))
        # Bounds on the decision vector z = (vec U, vec X): inputs in [-1, 1], speeds in [0, v_max].
        lbx = np.concatenate((-np.ones(nu * h), np.full(nx * (h + 1), -np.inf)))
        ubx = np.concatenate((np.ones(nu * h), np.full(nx * (h + 1), np.inf)))
        speed_idx = nu * h + np.arange(1, h + 1) * nx + (nx - 1)
        lbx[speed_idx], ubx[speed_idx] = 0.0, v_max
        self.lbx, self.ubx = lbx, ubx
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        z = ca.vertcat(ca.vec(U), ca.vec(X))
        par = ca.vertcat(p_x0, p_nom, ca.vec(p_obs), ca.vec(p_rsq), p_route, p_u0)
        opts = {"print_level": 0, "max_iter": cfg.max_iter, "tol": 1e-8, "acceptable_tol": 1e-6, "sb": "yes"}
        if warm:
            opts.update(
                {
                    "warm_start_init_point": "yes",
                    "warm_start_bound_push": 1e-6,
                    "warm_start_mult_bound_push": 1e-6,
                    "mu_init": 1e-3,
                }
            )
        nlp = {"x": z, "p": par, "f": obj, "g": ca.vertcat(*g)}
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, {"print_time": False, "error_on_fail": False, "ipopt": opts})
        self.nu, self.nx, self.m = nu, nx, m

    def point(self, p: MPCProblem, guess_u: np.ndarray, guess_x: np.ndarray, u0=None) -> tuple[np.ndarray, np.ndarray]:
        """``(z, parameters)`` of this NLP for inputs ``guess_u`` (H, 2) and states ``guess_x`` (H + 1, nx)."""
        nu = self.nu
        obs, rsq = _obstacle_parameters(p, self.cfg, self.m)
        u0v = np.zeros(nu) if u0 is None else np.asarray(u0, float)[:nu]
        par = np.concatenate(
            (p.x0, p.nominal[:nu], obs.transpose(0, 1, 2).reshape(-1), rsq, np.asarray(p.route, float), u0v)
        )
        return np.concatenate((guess_u[:, :nu].reshape(-1), guess_x.reshape(-1))), par

    def bounds(self, p: MPCProblem, u0=None) -> tuple[np.ndarray, np.ndarray]:
        return self.lbx, self.ubx

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(inputs (H, nu), states (H + 1, nx))`` of a decision vector."""
        h, nu = self.cfg.horizon, self.nu
        return z[: nu * h].reshape(h, nu), z[nu * h :].reshape(h + 1, self.nx)

    def solve(self, p: MPCProblem, guess_u: np.ndarray, guess_x: np.ndarray, u0=None, lam=None):
        return _solve(self, p, guess_u, guess_x, u0, lam)


class _StagedBuilt:
    """``_Built``'s NLP in stage order, for Fatrop: z = (x_0, u_0, x_1, u_1, ..., x_H), each stage's constraints
    after its gap-closing dynamics, so that CasADi detects the optimal control structure (``structure_detection``)
    and Fatrop solves each Newton system by a Riccati recursion over the horizon instead of one sparse LDL^T of
    the whole KKT system. Two rewrites keep every term inside a stage, and both leave the feasible set and the
    optimum unchanged: the state carries the previous input (x_k = (state_k, u_{k-1})), so the smoothness term
    is stage-local; and a step's midpoint rows take the next state as the model's step from this stage rather
    than the next stage's variables. The initial state (and, with ``fixed_first``, u_0) are fixed by bounds."""

    status_key = "unified_return_status"  # Fatrop's own return status is a bare integer

    def __init__(self, is_vehicle: bool, cfg: NMPCConfig, sim_cfg: SimConfig, fixed_first: bool, warm: bool, m: int):
        self.is_vehicle, self.cfg, self.fixed_first, self.warm = is_vehicle, cfg, fixed_first, warm
        h = cfg.horizon
        nu = 2 if is_vehicle else 1
        nx = 4 if is_vehicle else 2
        na = nx + nu
        Xs = [ca.SX.sym(f"x{k}", na) for k in range(h + 1)]
        Us = [ca.SX.sym(f"u{k}", nu) for k in range(h)]
        p_nom = ca.SX.sym("nom", nu)
        p_obs = ca.SX.sym("obs", 2, (h + 1) * m)
        p_rsq = ca.SX.sym("rsq", 1, m)
        p_route = ca.SX.sym("route", 3)
        half, v_max, step = _sym_model(is_vehicle, sim_cfg)
        cov = disc_cover(half)
        self.cover = cov
        edge = ROAD_EDGE_Y_M - cov.radius_m
        obj = ca.sum1(ACTION_WEIGHT[:nu] * (Us[0] - p_nom) ** 2)
        for k in range(1, h):
            obj += cfg.rho * ca.sumsqr(Us[k] - Xs[k][nx:])
        g, lbg, ubg, eq = [], [], [], []

        def rows(expr, lo, hi, equality=False):
            g.append(expr)
            lbg.append(np.broadcast_to(lo, (expr.numel(),)))
            ubg.append(np.broadcast_to(hi, (expr.numel(),)))
            eq.extend([equality] * expr.numel())

        def discs_clear(state, ob, road):
            for cxd, cyd in _sym_centres(is_vehicle, cov.offsets_m, state, p_route):
                rows(((cxd - ob[0, :]) ** 2 + (cyd - ob[1, :]) ** 2 - p_rsq).T, 0.0, np.inf)
                if road and is_vehicle:
                    rows(cyd, -edge, edge)

        z = []
        for k in range(h + 1):
            z.append(Xs[k])
            if k < h:
                z.append(Us[k])
                nxt = step(Xs[k][:nx], Us[k])
                rows(Xs[k + 1] - ca.vertcat(nxt, Us[k]), 0.0, 0.0, equality=True)
            if k >= 1:
                discs_clear(Xs[k][:nx], p_obs[:, k * m : (k + 1) * m], road=True)
            if k < h and cfg.midpoints:
                ob = 0.5 * (p_obs[:, k * m : (k + 1) * m] + p_obs[:, (k + 1) * m : (k + 2) * m])
                discs_clear(0.5 * (Xs[k][:nx] + nxt), ob, road=False)
        lbx, ubx = [], []
        for k in range(h + 1):
            lo, hi = np.full(na, -np.inf), np.full(na, np.inf)
            if k >= 1:
                lo[nx - 1], hi[nx - 1] = 0.0, v_max
            else:
                lo[nx:], hi[nx:] = 0.0, 0.0  # no input before the first
            lbx.append(lo)
            ubx.append(hi)
            if k < h:
                lbx.append(-np.ones(nu))
                ubx.append(np.ones(nu))
        self.lbx, self.ubx = np.concatenate(lbx), np.concatenate(ubx)
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        self.stride = na + nu
        opts = {"print_level": 0, "max_iter": cfg.max_iter, "tol": 1e-8}
        if warm:
            opts.update({"mu_init": 1e-3})
        nlp = {"x": ca.vertcat(*z), "p": ca.vertcat(p_nom, ca.vec(p_obs), ca.vec(p_rsq), p_route), "f": obj}
        nlp["g"] = ca.vertcat(*g)
        self.solver = ca.nlpsol(
            "nmpc_staged",
            "fatrop",
            nlp,
            {
                "structure_detection": "auto",
                "equality": eq,
                "print_time": False,
                "error_on_fail": False,
                "fatrop": opts,
            },
        )
        self.nu, self.nx, self.m = nu, nx, m

    def point(self, p: MPCProblem, guess_u: np.ndarray, guess_x: np.ndarray, u0=None) -> tuple[np.ndarray, np.ndarray]:
        """``(z, parameters)``, as ``_Built.point`` (``u0`` is fixed by ``bounds`` here)."""
        h, nu = self.cfg.horizon, self.nu
        obs, rsq = _obstacle_parameters(p, self.cfg, self.m)
        par = np.concatenate((p.nominal[:nu], obs.reshape(-1), rsq, np.asarray(p.route, float)))
        gu = guess_u[:, :nu]
        stages = [(guess_x[k], gu[k - 1] if k else np.zeros(nu), gu[k] if k < h else []) for k in range(h + 1)]
        return np.concatenate([np.concatenate(parts) for parts in stages]), par

    def bounds(self, p: MPCProblem, u0=None) -> tuple[np.ndarray, np.ndarray]:
        nx, nu = self.nx, self.nu
        lbx, ubx = self.lbx.copy(), self.ubx.copy()
        lbx[:nx] = ubx[:nx] = p.x0
        if u0 is not None:
            lbx[nx + nu : self.stride] = ubx[nx + nu : self.stride] = np.asarray(u0, float)[:nu]
        return lbx, ubx

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, nx, nu, st = self.cfg.horizon, self.nx, self.nu, self.stride
        states = np.stack([z[k * st : k * st + nx] for k in range(h + 1)])
        return np.stack([z[k * st + nx + nu : (k + 1) * st] for k in range(h)]), states

    def solve(self, p: MPCProblem, guess_u: np.ndarray, guess_x: np.ndarray, u0=None, lam=None):
        return _solve(self, p, guess_u, guess_x, u0, lam)


def _solve(built, p: MPCProblem, guess_u: np.ndarray, guess_x: np.ndarray, u0, lam) -> dict:
    """One run of ``built``'s solver from the guess (and multipliers ``lam``, from a solve of the same NLP)."""
    z0, par = built.point(p, guess_u, guess_x, u0)
    lbx, ubx = built.bounds(p, u0)
    kw = {"x0": z0, "p": par, "lbx": lbx, "ubx": ubx, "lbg": built.lbg, "ubg": built.ubg}
    if lam is not None:
        kw["lam_g0"], kw["lam_x0"] = lam
    t0 = time.perf_counter()
    sol = built.solver(**kw)
    ms = 1e3 * (time.perf_counter() - t0)
    stats = built.solver.stats()
    u, states = built.unpack(np.asarray(sol["x"]).ravel())
    controls = np.zeros((built.cfg.horizon, 2))
    controls[:, : built.nu] = u
    return {
        "status": str(stats[built.status_key]),
        "success": bool(stats["success"]),
        "objective": float(sol["f"]),
        "controls": controls,
        "states": states,
        "lam": (np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel()),
        "solve_ms": ms,
        "iterations": int(stats["iter_count"]),
        "m": built.m,
        "solver": built.cfg.solver,
    }


def _obstacle_parameters(p: MPCProblem, cfg: NMPCConfig, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The obstacle discs' centres ``(H + 1, m, 2)`` and squared sample distances ``(m,)`` for an NLP of ``m``
    slots; unused slots hold a disc parked far off with distance 0."""
    n_obs = p.obstacles_r.size
    if n_obs > m:
        raise ValueError(f"{n_obs} obstacle discs; the NMPC was built for {m} (NMPCConfig.max_obstacle_discs)")
    obs = np.full((cfg.horizon + 1, m, 2), 1e4)
    obs[:, :n_obs] = p.obstacles_xy[: cfg.horizon + 1]
    rsq = np.zeros(m)
    rsq[:n_obs] = sample_distance(p, cfg) ** 2
    return obs, rsq


@functools.lru_cache(maxsize=512)  # both classes, modes and start kinds at every disc count of two horizons
def _built(
    is_vehicle: bool, cfg: NMPCConfig, sim_cfg: SimConfig, fixed_first: bool, warm: bool, m: int
) -> _Built | _StagedBuilt:
    kind = _StagedBuilt if cfg.solver == "fatrop" else _Built
    return kind(is_vehicle, cfg, sim_cfg, fixed_first, warm, m)


def solver_configs(cfg: NMPCConfig) -> list[NMPCConfig]:
    """One config per solver of ``cfg.solver``, in order (IPOPT first under ``"ipopt+fatrop"``); ``[cfg]`` for one."""
    solvers = cfg.solver.split("+")
    return [cfg] if len(solvers) == 1 else [replace(cfg, solver=solver) for solver in solvers]


def disc_count(n_discs: int, cfg: NMPCConfig) -> int:
    """The obstacle-disc count of the NLP that takes ``n_discs`` discs: the same count, and one (parked far
    away) for a problem without obstacles. Measured on `bench safety`'s warm H = 10 states, NLPs padded to
    4, 8, 16, ... discs took twice the solve time and 24% more IPOPT iterations, at the same first actions
    (within 7e-9); each NLP takes 50-230 ms to build, once."""
    if n_discs > cfg.max_obstacle_discs:
        raise ValueError(
            f"{n_discs} obstacle discs; the NMPC takes at most {cfg.max_obstacle_discs} (NMPCConfig.max_obstacle_discs)"
        )
    return max(n_discs, 1)


def _states_of(p: MPCProblem, controls: np.ndarray) -> np.ndarray:
    poses, speeds = _rollout(p, controls)
    if p.is_vehicle:
        return np.concatenate((poses, speeds[:, None]), -1)
    ex, ey, hd = p.route
    s = (poses[:, 0] - ex) * math.cos(hd) + (poses[:, 1] - ey) * math.sin(hd)
    return np.stack((s, speeds), -1)


def solve_start(
    p: MPCProblem,
    guess: np.ndarray,
    cfg: NMPCConfig = NMPCConfig(),
    name: str = "guess",
    u0=None,
    warm_from: dict | None = None,
) -> tuple[StartRecord, dict]:
    """One run of the NMPC's solver (IPOPT under ``"ipopt+fatrop"``) from holding ``guess`` (2,) over the
    horizon, from the plan ``guess`` (H, 2), or from ``warm_from``'s solution shifted by a step (its multipliers
    too where it came from the same NLP)."""
    cfg = solver_configs(cfg)[0]
    h = cfg.horizon
    m = disc_count(p.obstacles_r.size, cfg)
    built = _built(p.is_vehicle, cfg, p.sim_cfg, u0 is not None, warm_from is not None, m)
    if warm_from is not None:
        gu = np.vstack((warm_from["controls"][1:], warm_from["controls"][-1:]))
        # Multipliers carry over only between NLPs of the same shape and layout (one solver's).
        same_nlp = warm_from.get("m") == m and warm_from.get("solver", "ipopt") == built.cfg.solver
        lam = warm_from["lam"] if same_nlp else None
    else:
        guess = np.asarray(guess, float)
        if guess.ndim == 2 and guess.shape != (h, 2):
            raise ValueError(f"a plan guess must be ({h}, 2), got {guess.shape}")
        gu = guess.copy() if guess.ndim == 2 else np.repeat(guess[None], h, 0)
        if u0 is not None:
            gu[0] = u0
        lam = None
    gx = _states_of(p, np.clip(gu, -1, 1))
    out = built.solve(p, gu, gx, u0=u0, lam=lam)
    viol, _ = _violation(p, out["controls"], cfg)
    feasible = out["success"] and viol <= cfg.feasibility_tol
    rec = StartRecord(
        name,
        out["status"],
        feasible,
        out["objective"],
        out["controls"][0].copy(),
        out["solve_ms"],
        out["iterations"],
        viol,
    )
    return rec, out


def default_starts(p: MPCProblem, cfg: NMPCConfig, extra: dict[str, np.ndarray] | None = None) -> dict:
    """Named initial guesses: hold nominal, full brake, the given ones (DMPS, CBF), and random ones."""
    starts = {"nominal": np.asarray(p.nominal, float), "brake": np.array([-1.0, 0.0])}
    if p.is_vehicle:
        starts["brake"][1] = p.nominal[1]
    starts.update(extra or {})
    starts.update(_random_starts(p, np.random.default_rng(cfg.seed), cfg.random_starts, "random"))
    return starts


def _random_starts(p: MPCProblem, rng: np.random.Generator, n: int, prefix: str) -> dict:
    """``n`` uniform random actions named ``prefix0``, ``prefix1``, ... (robots: steering 0)."""
    starts = {}
    for k in range(n):
        r = rng.uniform(-1, 1, 2)
        if not p.is_vehicle:
            r[1] = 0.0
        starts[f"{prefix}{k}"] = r
    return starts


SECOND_PASS_RANDOM = 24
"""Random starts of ``NMPCConfig.wide_search``'s second pass. Of the 13 states where the divergence campaigns
shipped before it had found DMPS's action unsafe, it found DMPS's action safe at one (docs/RESULTS.md)."""


def second_pass_starts(p: MPCProblem, hint, cfg: NMPCConfig) -> dict:
    """The second pass's initial guesses (``NMPCConfig.wide_search``): full braking at 9 steering angles
    (robots: one), holding 5 accelerations at ``hint``'s steering, and ``SECOND_PASS_RANDOM`` random actions
    (seeded apart from ``default_starts``' ones)."""
    hint = np.asarray(hint, float)
    steers = np.linspace(-1, 1, 9) if p.is_vehicle else [0.0]
    starts = {f"brake_steer{d:+.2f}": np.array([-1.0, d]) for d in steers}
    starts.update(
        {f"hold_accel{a:+.2f}": np.array([a, hint[1] if p.is_vehicle else 0.0]) for a in np.linspace(-1, 1, 5)}
    )
    starts.update(_random_starts(p, np.random.default_rng([cfg.seed, 1]), SECOND_PASS_RANDOM, "wide_random"))
    return starts


def _run_starts(p: MPCProblem, cfg: NMPCConfig, starts: dict, u0, prefix: str = "", first_feasible: bool = False):
    """Records and outputs of every start through each solver of ``cfg.solver`` (until the first feasible one)."""
    configs = solver_configs(cfg)
    recs, outs = [], []
    for name, guess in starts.items():
        for one in configs:
            label = prefix + (name if len(configs) == 1 else f"{name}:{one.solver}")
            rec, out = solve_start(p, np.clip(np.asarray(guess, float), -1, 1), one, label, u0=u0)
            recs.append(rec)
            outs.append(out)
            if first_feasible and rec.feasible:
                return recs, outs
    return recs, outs


def solve_multistart(
    p: MPCProblem, cfg: NMPCConfig = NMPCConfig(), starts: dict | None = None, u0=None, fcl: bool = True
) -> MPCResult:
    """Every start (through each solver of ``cfg.solver``), then the best feasible one, re-checked with FCL
    (module doc). With two solvers a start's records are named ``start:solver``. Under ``cfg.wide_search`` a
    first pass without a feasible start is followed by a second (``second_pass_starts``, records named
    ``second:...``); ``extra["second_pass"]`` says whether the answer came from it."""
    starts = starts if starts is not None else default_starts(p, cfg)
    t0 = time.perf_counter()
    recs, outs = _run_starts(p, cfg, starts, u0)
    second = cfg.wide_search and not any(r.feasible for r in recs)
    if second:
        hint = u0 if u0 is not None else p.nominal
        more = _run_starts(p, cfg, second_pass_starts(p, hint, cfg), u0, "second:", first_feasible=u0 is not None)
        recs, outs = recs + more[0], outs + more[1]
    total_ms = 1e3 * (time.perf_counter() - t0)
    feas = [k for k, r in enumerate(recs) if r.feasible]
    if not feas:
        return MPCResult(None, False, math.inf, "", tuple(recs), 0.0, total_ms, None, None, None)
    best = min(feas, key=lambda k: recs[k].objective)
    firsts = np.array([recs[k].first_action for k in feas])
    spread = float(np.max(np.linalg.norm(firsts[:, None] - firsts[None], axis=-1))) if len(feas) > 1 else 0.0
    extra = {"best_out": outs[best], "second_pass": second}
    return _answer(p, cfg, recs, best, outs[best]["controls"], spread, total_ms, extra, fcl)


def _answer(p: MPCProblem, cfg: NMPCConfig, recs, best: int, controls, spread, solve_ms, extra, fcl) -> MPCResult:
    """The feasible answer of record ``recs[best]`` and its plan ``controls``, re-checked with FCL where ``fcl``."""
    _, poses = _violation(p, controls, cfg)
    clean, n_contacts = fcl_recheck(p, poses) if fcl else (None, 0)
    rec = recs[best]
    return MPCResult(
        rec.first_action.copy(),
        True,
        rec.objective,
        rec.name,
        tuple(recs),
        spread,
        solve_ms,
        controls,
        poses,
        clean,
        n_contacts,
        extra,
    )


IMPROVE_TOL = 1e-6
"""How much cheaper (objective) a plan of ``improve_with``'s candidates must be to replace the multi-start's answer.
The same optimum reached from two starts differs by up to ~1e-7 (solver tolerance): on the CMA-ES divergence
campaign's 96 states, 25 of the 26 candidates cheaper at all moved a* by 6e-7 or less, one by 0.28."""


def improve_with(p: MPCProblem, cfg: NMPCConfig, mpc: MPCResult, candidates: dict, fcl: bool = True) -> MPCResult:
    """The free multi-start ``mpc`` improved by other feasible plans of the same NLP.

    ``candidates``: name -> a ``safe_continuation`` result (first action fixed). Its feasible plan satisfies every
    constraint of the free NLP and has the same objective, so where it costs less than ``mpc``'s best, ``mpc``'s
    answer was not the optimum the multi-start reports. Each feasible candidate enters as a record named
    ``after_<name>`` (``after_<name>:<solver>`` with two solvers), and the free NLP is solved once more from its
    plan (through each solver of ``cfg.solver``, records ``from_<name>``). The cheapest feasible record wins where it
    is cheaper than ``mpc``'s by more than ``IMPROVE_TOL``, re-checked with FCL; ``spread`` stays over the free solves
    (the fixed first actions are not the NLP's choices). ``extra["improved_by"]``: the record that beat every start
    of ``mpc``, or None."""
    t0 = time.perf_counter()
    configs = solver_configs(cfg)
    recs, new_plans, free = list(mpc.starts), {}, [True] * len(mpc.starts)
    for name, c in candidates.items():
        if not c.feasible:
            continue
        rec = next(r for r in c.starts if r.feasible and r.name == c.best_start and r.objective == c.objective)
        new_plans[len(recs)] = c.controls
        solver = rec.name.rpartition(":")[2] if len(configs) > 1 else ""
        recs.append(replace(rec, name=f"after_{name}" + (f":{solver}" if solver else "")))
        free.append(False)
        for one in configs:
            label = f"from_{name}" + ("" if len(configs) == 1 else f":{one.solver}")
            r, out = solve_start(p, np.clip(c.controls, -1, 1), one, label)
            new_plans[len(recs)] = out["controls"]
            recs.append(r)
            free.append(True)
    ok = [k for k, r in enumerate(recs) if r.feasible]
    firsts = np.array([recs[k].first_action for k in ok if free[k]])
    spread = float(np.max(np.linalg.norm(firsts[:, None] - firsts[None], axis=-1))) if len(firsts) > 1 else 0.0
    solve_ms = mpc.solve_ms + 1e3 * (time.perf_counter() - t0)
    # The verdict needed the second pass only where neither the multi-start's nor any candidate's first pass had it.
    feasible = [c for c in candidates.values() if c.feasible]
    second = mpc.extra.get("second_pass", not mpc.feasible) and all(c.extra.get("second_pass") for c in feasible)
    extra = {**mpc.extra, "second_pass": bool(second) and (mpc.feasible or bool(feasible)), "improved_by": None}
    best = min((k for k in ok if k in new_plans), key=lambda k: recs[k].objective, default=None)
    if best is None or (mpc.feasible and recs[best].objective >= mpc.objective - IMPROVE_TOL):
        return replace(mpc, starts=tuple(recs), spread=spread, solve_ms=solve_ms, extra=extra)
    extra["improved_by"] = recs[best].name
    return _answer(p, cfg, recs, best, new_plans[best], spread, solve_ms, extra, fcl)


def fcl_recheck(p: MPCProblem, ego_poses: np.ndarray) -> tuple[bool, int]:
    """The ego's trajectory against the predicted obstacles with FCL on exact boxes."""
    pred = p.prediction
    h = len(ego_poses) - 1
    others = pred.poses[: h + 1]
    poses = np.concatenate((ego_poses[:, None], others), 1)
    on = np.ones(poses.shape[:2], bool)
    on[:, 1:] = np.abs(others[..., 0]) < 1e3  # agents parked far away are off the map
    half = np.concatenate((np.asarray(p.half_extent_m)[None], pred.half_extent_m), 0)
    contacts = check_trajectory(poses, on, half, swept=True, candidates=[(0, j) for j in range(1, poses.shape[1])])
    return len(contacts) == 0, len(contacts)


def realisable(p: MPCProblem, u) -> np.ndarray:
    """``u`` (normalised) with its acceleration clipped to what the simulator realises from the
    current speed: it clamps the speed to [0, v_max], so braking while stopped moves like a zero
    acceleration. The NLP has the speed bounds as constraints instead (no clamp), so a fixed first
    action is mapped to the same motion before it is fixed."""
    par = p.sim_cfg.vehicle if p.is_vehicle else p.sim_cfg.robot
    mid, half = accel_map(par)
    v, dt = float(p.x0[3] if p.is_vehicle else p.x0[1]), p.sim_cfg.dt_s
    a_lo = max(par.accel_min_mps2, -v / dt)
    a_hi = max(min(par.accel_max_mps2, (par.speed_max_mps - v) / dt), a_lo)
    out = np.array(u, float)
    out[0] = np.clip(out[0], (a_lo - mid) / half, (a_hi - mid) / half)
    return out


def safe_continuation(p: MPCProblem, u0, cfg: NMPCConfig = NMPCConfig(), fcl: bool = False) -> MPCResult:
    """Does a safe continuation exist after taking ``u0`` first? (NMPC with u_0 fixed; u_0 is first
    mapped to the motion the simulator realises, ``realisable``.)"""
    u0 = realisable(p, u0)
    brake = np.array([-1.0, u0[1] if p.is_vehicle else 0.0])
    starts = {"hold": u0, "brake_after": brake, "nominal_after": np.asarray(p.nominal, float)}
    return solve_multistart(p, cfg, starts, u0=u0, fcl=fcl)
