"""Closed-loop shield check: an ego behind the MPC shield or the CBF-QP, the others on fixed,
known straight-line trajectories at constant velocity (so both predictions are exact).

A case puts the others where the ego's nominal action (it keeps pushing on) leads into conflict:
robots crossing a vehicle's lane near the time it arrives, vehicles crossing a robot's corridor,
slower agents ahead. A case counts when its start is feasible: the NMPC over the whole run
(H = ``steps``) has a solution from the first state. Both shields then run the same case, and
every step is checked with FCL on exact boxes (discrete at each step; swept between steps).

Issue 4's property: the MPC-shielded ego never overlaps. The CBF-shielded rate is measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.cbf import CBFFilter
from controllers.mpc_shield import MPCShield, step_ego
from controllers.nmpc import NMPCConfig, problem_from_scene
from controllers.scene import Prediction, scene_from_agents
from sim.config import SimConfig
from sim.fcl_check import check_trajectory

PARKED_M = 1e4
"""Where an obstacle is put after the end of the run (the NMPC then ignores it)."""


@dataclass(frozen=True)
class ClosedLoopCase:
    seed: int
    ego: dict
    """kind, x, y, heading, speed (robots also s: arc length travelled on a straight corridor)."""
    others: tuple[dict, ...]
    """kind, x, y, heading, speed at step 0; each moves on a straight line at constant speed."""
    nominal: np.ndarray
    """(2,) the ego's nominal action, normalised units, held over the run."""
    steps: int

    def others_at(self, k: np.ndarray | int, dt: float) -> np.ndarray:
        """(len(k), M, 3) poses of the others at steps k."""
        k = np.atleast_1d(np.asarray(k, float))
        out = np.zeros((len(k), len(self.others), 3))
        for m, o in enumerate(self.others):
            out[:, m, 0] = o["x"] + o["speed"] * math.cos(o["heading"]) * k * dt
            out[:, m, 1] = o["y"] + o["speed"] * math.sin(o["heading"]) * k * dt
            out[:, m, 2] = o["heading"]
        return out


def make_case(seed: int, steps: int = 15, cfg: SimConfig = SimConfig()) -> ClosedLoopCase:
    """A seeded case (module doc)."""
    rng = np.random.default_rng(seed)
    dt = cfg.dt_s
    others = []
    horizon_s = steps * dt
    if rng.random() < 0.5:
        lane_y = float(rng.choice([-5.25, -1.75]))
        v = float(rng.uniform(4.0, cfg.vehicle.speed_max_mps))
        ego = dict(kind="vehicle", x=float(rng.uniform(-40, -15)), y=lane_y, heading=0.0, speed=v, steer=0.0)
        nominal = np.array([rng.uniform(0.3, 1.0), 0.0])
        for _ in range(int(rng.integers(1, 4))):
            if rng.random() < 0.75:  # a robot crossing the lane near the time the ego gets there
                tau = rng.uniform(0.2, 1.0) * horizon_s + 0.5
                x_c = ego["x"] + 0.5 * cfg.vehicle.length_m + v * tau
                vr = float(rng.uniform(0.4, cfg.robot.speed_max_mps))
                north = rng.random() < 0.5
                t_c = tau + rng.uniform(-0.6, 0.6)
                y0 = lane_y - vr * t_c if north else lane_y + vr * t_c
                others.append(dict(kind="robot", x=x_c, y=y0, heading=math.pi / 2 if north else -math.pi / 2, speed=vr))
            else:  # a slower vehicle ahead in the same lane
                gap = rng.uniform(6.0, 25.0)
                slow = v * rng.uniform(0, 0.7)
                others.append(dict(kind="vehicle", x=ego["x"] + gap, y=lane_y, heading=0.0, speed=slow))
    else:
        x_c = float(rng.choice([-12.0, -4.0, 4.0, 12.0]))
        s0 = float(rng.uniform(0.0, 6.0))
        vr = float(rng.uniform(0.3, cfg.robot.speed_max_mps))
        ego = dict(kind="robot", x=x_c, y=-11.0 + s0, heading=math.pi / 2, speed=vr, s=s0)
        nominal = np.array([rng.uniform(0.0, 1.0), 0.0])
        for _ in range(int(rng.integers(1, 4))):
            if rng.random() < 0.75:  # a vehicle crossing the corridor near the time the ego reaches its lane
                lane_y = float(rng.choice([-5.25, -1.75, 1.75, 5.25]))
                reach = max(lane_y - 0.5 * cfg.robot.length_m - ego["y"], 0.0)
                tau = reach / max(vr, 0.3) + rng.uniform(-0.5, 0.5)
                tau = float(np.clip(tau, 0.2, horizon_s + 0.5))
                vv = float(rng.uniform(3.0, cfg.vehicle.speed_max_mps))
                east = lane_y < 0
                x0 = x_c - vv * tau if east else x_c + vv * tau
                others.append(dict(kind="vehicle", x=x0, y=lane_y, heading=0.0 if east else math.pi, speed=vv))
            else:  # a slower robot ahead on the same corridor
                gap = rng.uniform(0.9, 3.0)
                others.append(
                    dict(kind="robot", x=x_c, y=ego["y"] + gap, heading=math.pi / 2, speed=vr * rng.uniform(0, 0.6))
                )
    return ClosedLoopCase(seed, ego, tuple(others), nominal, steps)


def _ego_agent(case: ClosedLoopCase, pose: np.ndarray, speed: float, s: float, steer: float) -> dict:
    e = case.ego
    if e["kind"] == "vehicle":
        return dict(kind="vehicle", x=pose[0], y=pose[1], heading=pose[2], speed=speed, steer=steer)
    return dict(kind="robot", x=pose[0], y=pose[1], heading=pose[2], speed=speed, s=s)


def _scene(case: ClosedLoopCase, ego: dict, k: int, cfg: SimConfig):
    now = case.others_at(k, cfg.dt_s)[0]
    agents = [ego] + [dict(o, x=float(p[0]), y=float(p[1])) for o, p in zip(case.others, now, strict=True)]
    return scene_from_agents(agents, cfg)


def run_case(
    case: ClosedLoopCase,
    shield: str,
    cfg: SimConfig = SimConfig(),
    swept_bound: bool = True,
    nmpc_solver: str = "ipopt",
) -> dict:
    """Runs one shield ("mpc" or "cbf") on the case; returns the FCL verdict and counters.

    ``feasible_start`` is False (and nothing else is run) when the MPC finds no solution from the
    first state; the case then does not count for either shield. ``swept_bound`` and ``nmpc_solver`` are the
    NMPC's (``NMPCConfig.swept_bound``, ``NMPCConfig.solver``; ``MPCShield.act`` tries each solver in turn).
    """
    dt = cfg.dt_s
    n_cfg = NMPCConfig(horizon=case.steps, swept_bound=swept_bound, solver=nmpc_solver)
    mpc = MPCShield(n_cfg)
    cbf = CBFFilter()
    e = case.ego
    pose = np.array([e["x"], e["y"], e["heading"]])
    speed, s, steer = e["speed"], e.get("s", 0.0), e.get("steer", 0.0)
    poses = [pose]
    stats = {"feasible_start": True, "infeasible_cbf_steps": 0, "relaxed_cbf_steps": 0}
    for k in range(case.steps):
        scene = _scene(case, _ego_agent(case, pose, speed, s, steer), k, cfg)
        steps_k = np.arange(k, k + n_cfg.horizon + 1)
        pred_poses = case.others_at(steps_k, dt)
        pred_poses[steps_k > case.steps, :, :2] = PARKED_M  # after the run: nothing to avoid
        pred = Prediction(np.arange(1, scene.n), pred_poses, scene.half_extent_m[1:], "replay")
        p = problem_from_scene(scene, 0, case.nominal, pred)
        if shield == "mpc":
            u = mpc.act(p)
            if k == 0 and mpc.plan is None:
                return {**stats, "feasible_start": False}
        else:
            r = cbf.filter(scene, 0, case.nominal)
            u = r.action
            stats["infeasible_cbf_steps"] += int(r.infeasible)
            stats["relaxed_cbf_steps"] += int(r.status == "relaxed")
        new_pose, speed = step_ego(p, u)
        if e["kind"] == "robot":
            s += float(np.hypot(*(new_pose[:2] - pose[:2])))
        steer = float(u[1]) * cfg.vehicle.steer_max_rad
        pose = new_pose
        poses.append(pose)
    ego_poses = np.array(poses)
    all_poses = np.concatenate((ego_poses[:, None], case.others_at(np.arange(case.steps + 1), dt)), 1)
    half = scene.half_extent_m
    on = np.ones(all_poses.shape[:2], bool)
    contacts = check_trajectory(all_poses, on, half, swept=True, candidates=[(0, j) for j in range(1, len(half))])
    discrete = [c for c in contacts if c.kind == "discrete"]
    out = {
        **stats,
        "overlap": bool(discrete),
        "first_overlap_step": min((c.step for c in discrete), default=None),
        "swept_contacts": sum(c.kind == "swept" for c in contacts),
        # Confirmed by rotation-aware dense sampling of the motion (FCL's CCD here is translation
        # only per sub-step, so on a turning vehicle it can report a contact the exact motion
        # misses by millimetres).
        "swept_contacts_sampled": sum(c.kind == "swept" and c.sampled for c in contacts),
        "ego": e["kind"],
    }
    if shield == "mpc":
        out.update({"kept_plan_steps": mpc.kept, "braked_steps": mpc.braked})
    return out


def shield_report(
    n_cases: int = 200,
    steps: int = 15,
    first_seed: int = 0,
    progress=None,
    swept_bound: bool = True,
    nmpc_solver: str = "ipopt",
) -> dict:
    """Both shields on the first ``n_cases`` cases with a feasible start (seeds from ``first_seed``); the
    start's feasibility and the MPC shield use the NMPC with or without ``swept_bound``, through
    ``nmpc_solver``."""
    from sim.metrics import wilson_interval

    rows, seed, skipped = [], first_seed, 0
    while len(rows) < n_cases:
        case = make_case(seed, steps)
        m = run_case(case, "mpc", swept_bound=swept_bound, nmpc_solver=nmpc_solver)
        if m["feasible_start"]:
            c = run_case(case, "cbf")
            rows.append({"seed": seed, "ego": case.ego["kind"], "mpc": m, "cbf": c})
            if progress:
                progress(len(rows))
        else:
            skipped += 1
        seed += 1

    def rate(key: str, field: str) -> dict:
        k = sum(bool(r[key][field]) for r in rows)
        lo, hi = wilson_interval(k, len(rows))
        return {"count": k, "of": len(rows), "percent": 100.0 * k / len(rows), "ci95": [100 * lo, 100 * hi]}

    return {
        "cases": len(rows),
        "infeasible_starts_skipped": skipped,
        "steps": steps,
        "swept_bound": swept_bound,
        "nmpc_solver": nmpc_solver,
        "seeds": [first_seed, seed - 1],
        "mpc_overlap": rate("mpc", "overlap"),
        "cbf_overlap": rate("cbf", "overlap"),
        "mpc_swept_contact_cases": rate("mpc", "swept_contacts"),
        "cbf_swept_contact_cases": rate("cbf", "swept_contacts"),
        "mpc_swept_sampled_cases": rate("mpc", "swept_contacts_sampled"),
        "cbf_swept_sampled_cases": rate("cbf", "swept_contacts_sampled"),
        "mpc_kept_plan_steps": sum(r["mpc"]["kept_plan_steps"] for r in rows),
        "mpc_braked_steps": sum(r["mpc"]["braked_steps"] for r in rows),
        "cbf_infeasible_steps": sum(r["cbf"]["infeasible_cbf_steps"] for r in rows),
        "rows": rows,
    }
