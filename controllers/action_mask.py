"""AM-MAPPO's action masking (DESIGN.md section 6): a discrete action set per class, and a
constant-velocity prediction that forbids actions predicted to collide.

For each agent and each candidate action held for ``horizon`` steps, the ego is rolled out with
its true dynamics (bicycle or path motion) while the k nearest other agents move at constant
velocity. Footprints are covered by discs: three along a vehicle, one for a robot. A candidate
is forbidden when any ego disc comes within ``margin_m`` of any other disc at a checked step, or,
for a vehicle, when its predicted footprint comes within ``edge_margin_m`` of a road edge (leaving
the road ends a vehicle as a collision does). When every candidate is forbidden the agent brakes
fully (steering straight), which is always in the set.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from sim.config import SimConfig
from sim.dynamics import vehicle_step
from sim.map import ROAD_EDGE_Y_M
from sim.sensors import gather_partners, nearest_partners

VEHICLE_ACCELS = (-8.0, -4.0, -2.0, 0.0, 1.5, 3.0)
VEHICLE_STEERS = (-0.1, -0.03, 0.0, 0.03, 0.1)
"""Steering angles, rad. At 13.9 m/s, 0.03 rad turns a vehicle at 0.14 rad/s (lane keeping) and 0.1 rad
at 0.48 rad/s (a lane change in about 2 s)."""
ROBOT_ACCELS = (-1.0, 0.0, 1.0)


def vehicle_actions() -> torch.Tensor:
    """(30, 2) physical (accel, steer), accelerations major: index a * len(VEHICLE_STEERS) + s."""
    return torch.tensor(list(itertools.product(VEHICLE_ACCELS, VEHICLE_STEERS)))


def robot_actions() -> torch.Tensor:
    """(3, 2) physical (accel, 0)."""
    return torch.tensor([[a, 0.0] for a in ROBOT_ACCELS])


VEHICLE_BRAKE_INDEX = VEHICLE_STEERS.index(0.0)  # (-8.0, 0.0): the first acceleration, straight
ROBOT_BRAKE_INDEX = 0


@dataclass(frozen=True)
class MaskParams:
    horizon: int = 20
    """Steps predicted (2 s: a vehicle at 50 km/h needs 1.74 s to stop at 8 m/s^2)."""
    check_every: int = 2
    """Check every n-th predicted step."""
    k_nearest: int = 24
    """Partners checked, nearest first (24: every other agent of a dense scene). Six missed most of the
    robots that AM-MAPPO's vehicles hit (docs/RESULTS.md, eleventh session)."""
    margin_m: float = 0.3
    edge_margin_m: float = 0.2
    """Least predicted clearance of a vehicle's footprint from the road edge, m."""


def disc_offsets(is_vehicle: torch.Tensor, cfg: SimConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) offsets along the heading and (N,) radii of each slot's disc cover.

    A vehicle of length L and width W gets three discs at -L/3, 0, L/3 with radius
    sqrt((L/6)^2 + (W/2)^2), which covers its rectangle; a robot gets one disc (repeated) with the
    radius of its half diagonal.
    """
    v, r = cfg.vehicle, cfg.robot
    lv = v.length_m / 3.0
    off_v = torch.tensor([-lv, 0.0, lv])
    rad_v = math.hypot(v.length_m / 6.0, v.width_m / 2.0)
    rad_r = math.hypot(r.length_m / 2.0, r.width_m / 2.0)
    off = torch.where(is_vehicle[:, None], off_v, torch.zeros(3))
    rad = torch.where(is_vehicle, rad_v, rad_r)
    return off, rad


def action_mask(batch, state, cfg: SimConfig, params: MaskParams = MaskParams()) -> tuple[torch.Tensor, torch.Tensor]:
    """Valid-action masks: (B, Nv, 30) for vehicles and (B, Nr, 3) for robots."""
    iv = batch.is_vehicle
    nv = int(iv.sum())
    b, n = state.speed_mps.shape
    dtype = state.pos_m.dtype
    off, rad = disc_offsets(iv, cfg)
    off, rad = off.to(dtype), rad.to(dtype)
    k = min(params.k_nearest, n - 1)
    idx, near_ok = nearest_partners(state.pos_m, state.active, k)  # (B, N, k)
    cos_h, sin_h = torch.cos(state.heading_rad), torch.sin(state.heading_rad)
    vel = state.speed_mps[..., None] * torch.stack((cos_h, sin_h), -1)

    def gather(x):
        return gather_partners(x, idx)

    o_pos, o_vel, o_hd = gather(state.pos_m), gather(vel), gather(state.heading_rad)
    o_off, o_rad = off[idx], rad[idx]  # (B, N, k, 3), (B, N, k)
    o_dir = torch.stack((torch.cos(o_hd), torch.sin(o_hd)), -1)

    # Discs of a box at offsets a_i along its heading: the squared gap between ego disc i and other disc j
    # is |d + a_i e - b_j o|^2 = |d|^2 + a_i^2 + b_j^2 + 2 a_i d.e - 2 b_j d.o - 2 a_i b_j e.o, with d the
    # centre difference and e, o the unit headings. Pairs whose centres are farther apart than both disc
    # covers' bounding radii cannot hit, so the (i, j) grid is formed only for the remaining pairs.
    bound = off.abs().amax(-1) + rad  # (N,) bounding radius of each slot's disc cover
    o_bound = bound[idx]  # (B, N, k)
    horizon_s = params.horizon * cfg.dt_s
    checked = [step for step in range(1, params.horizon + 1) if step % params.check_every == 0]
    t_checked = torch.tensor([step * cfg.dt_s for step in checked], dtype=dtype)  # (T,)

    def forbidden(ego_x, ego_y, ego_hd, rows, cap):
        """(B, n', K): some checked step of each candidate comes within reach of a partner.

        ego_x, ego_y, ego_hd (B, n', T, K): the candidates' centres and headings at the checked steps
        ``t_checked``; rows: slot slice of the egos; cap (B, n'): a speed no candidate exceeds, so that an
        ego's centre is within cap t of where it starts. A partner farther from that disc at a checked
        step than both covers' bounding radii cannot pass the test below then, so only the remaining
        (pair, step) combinations are formed (the result is the same as forming all of them)."""
        far = (bound[rows][None, :, None] + o_bound[:, rows] + params.margin_m) ** 2  # (B, n', k)
        op = o_pos[:, rows][..., None, :] + o_vel[:, rows][..., None, :] * t_checked[:, None]  # (B, n', k, T, 2)
        gap = (state.pos_m[:, rows, None, None, :] - op).norm(dim=-1)  # from each ego's start
        slack = 1e-3 + 1e-5 * gap  # covers rounding in positions of some 100 m
        reach = cap[..., None, None] * t_checked + far.sqrt()[..., None]
        qb, qr, qk, qt = (near_ok[:, rows, :, None] & (gap - slack < reach)).nonzero(as_tuple=True)  # Q
        # x and y apart: contiguous (Q, K) grids, each term as |d|^2's two-element sum would form it
        dx = ego_x[qb, qr, qt] - op[qb, qr, qk, qt, 0][:, None]
        dy = ego_y[qb, qr, qt] - op[qb, qr, qk, qt, 1][:, None]
        dd = dx * dx + dy * dy
        close = dd < far[qb, qr, qk][:, None]
        qi, ki = close.nonzero(as_tuple=True)  # M candidate (pair, step, action) triples
        bi, ri, ji, ti = qb[qi], qr[qi], qk[qi], qt[qi]
        d = torch.stack((dx[qi, ki], dy[qi, ki]), -1)  # (M, 2)
        hd = ego_hd[bi, ri, ti, ki]
        e_dir = torch.stack((torch.cos(hd), torch.sin(hd)), -1)
        od = o_dir[:, rows][bi, ri, ji]
        de, do, eo = (d * e_dir).sum(-1), (d * od).sum(-1), (e_dir * od).sum(-1)
        a = off[rows][ri][:, :, None]  # (M, 3, 1) ego offsets
        bo = o_off[:, rows][bi, ri, ji][:, None, :]  # (M, 1, 3) other offsets
        g2 = dd[qi, ki][:, None, None] + a * a + bo * bo + 2.0 * a * de[:, None, None]
        g2 = g2 - 2.0 * bo * do[:, None, None] - 2.0 * a * bo * eo[:, None, None]
        r = o_rad[:, rows][bi, ri, ji] + rad[rows][ri] + params.margin_m
        hit = g2.flatten(1).amin(-1) < r * r
        bad = torch.zeros(ego_hd.shape[0], ego_hd.shape[1], ego_hd.shape[3], dtype=torch.bool)
        bad[bi[hit], ri[hit], ki[hit]] = True
        return bad

    hv, wv = 0.5 * cfg.vehicle.length_m, 0.5 * cfg.vehicle.width_m
    edge_y = ROAD_EDGE_Y_M - params.edge_margin_m

    def off_road(ego_pos, ego_hd):
        """Vehicles' predicted footprints past the road edge: the box's extent across the road is
        hl |sin h| + hw |cos h| about its centre."""
        extent = hv * torch.sin(ego_hd).abs() + wv * torch.cos(ego_hd).abs()
        return ego_pos[..., 1].abs() + extent > edge_y

    masks = []
    for rows, acts in ((slice(0, nv), vehicle_actions()), (slice(nv, n), robot_actions())):
        acts = acts.to(dtype)
        kk = acts.shape[0]
        pos = state.pos_m[:, rows, None, :].expand(-1, -1, kk, -1)
        hd = state.heading_rad[:, rows, None].expand(-1, -1, kk)
        sp = state.speed_mps[:, rows, None].expand(-1, -1, kk)
        bad = torch.zeros(pos.shape[:-1], dtype=torch.bool)
        if pos.shape[1] == 0:
            masks.append(~bad)
            continue
        is_veh_rows = rows.start == 0
        speed_max = cfg.vehicle.speed_max_mps if is_veh_rows else cfg.robot.speed_max_mps
        v0 = state.speed_mps[:, rows]
        # Each step moves the centre by at most its mean speed x dt, and no speed exceeds this cap.
        cap = torch.maximum(v0, (v0 + float(acts[:, 0].max()) * horizon_s).clamp(max=speed_max))
        at_checks = []
        for step in range(1, params.horizon + 1):
            if is_veh_rows:
                pos, hd, sp = vehicle_step(
                    pos, hd, sp, acts[:, 0], acts[:, 1], cfg.vehicle.wheelbase_m, cfg.vehicle.speed_max_mps, cfg.dt_s
                )
            else:
                v_next = (sp + acts[:, 0] * cfg.dt_s).clamp(0.0, cfg.robot.speed_max_mps)
                move = 0.5 * (sp + v_next) * cfg.dt_s
                pos = pos + move[..., None] * torch.stack((torch.cos(hd), torch.sin(hd)), -1)
                sp = v_next
            if step % params.check_every == 0:
                at_checks.append((pos[..., 0], pos[..., 1], hd))
                if is_veh_rows:
                    bad = bad | off_road(pos, hd)
        ego_x, ego_y, ego_hd = (torch.stack([c[i] for c in at_checks], 2) for i in range(3))  # (B, n', T, K)
        masks.append(~(bad | forbidden(ego_x, ego_y, ego_hd, rows, cap)))
    return masks[0], masks[1]
