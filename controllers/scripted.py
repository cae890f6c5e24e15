"""A scripted baseline: lane keeping, speed tracking, naive yielding. Batched over (B, N).

It reads the simulator state directly (privileged), so episodes can run before any learning
exists. It is deliberately simple and not collision-free.

Vehicles:
- steering ``delta = clip(-k_y * e_y - k_psi * e_psi)`` on the lateral offset from the entry
  lane and the heading error;
- acceleration from the Intelligent Driver Model (Treiber et al., 2000),
  ``a = a_max (1 - (v / v0)^4 - (s* / g)^2)``, ``s* = s0 + v T + v dv / (2 sqrt(a_max b))``,
  where the "leader" is the nearest agent ahead in the lane band, or a robot predicted (at
  constant velocity) to be in the band when the vehicle gets there.
Robots: full speed, except that they stop short of the road while a vehicle is due at their
crossing within ``yield_time_s``, and keep a gap to any robot just ahead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from sim.config import SimConfig
from sim.geometry import wrap_angle
from sim.map import ROAD_EDGE_Y_M
from sim.state import ScenarioBatch, SimState


@dataclass(frozen=True)
class ScriptedParams:
    """Gains and thresholds of the scripted controller."""

    k_lateral: float = 0.25
    """Steering per m of lateral offset, rad/m."""
    k_heading: float = 1.2
    """Steering per rad of heading error."""
    idm_accel_mps2: float = 2.0
    idm_brake_mps2: float = 3.0
    idm_headway_s: float = 1.0
    idm_min_gap_m: float = 2.0
    band_margin_m: float = 0.8
    """Extra half width of the lane band in which an agent counts as ahead, m."""
    prediction_s: float = 4.0
    """Look-ahead of the constant-velocity prediction of robots, s."""
    yield_time_s: float = 3.5
    """A robot waits while a vehicle reaches its crossing within this time, s."""
    robot_gap_m: float = 1.4
    """Robots brake when another robot is this close ahead, m (centre to centre)."""


def scripted_action(
    batch: ScenarioBatch, state: SimState, cfg: SimConfig, params: ScriptedParams = ScriptedParams()
) -> torch.Tensor:
    """(B, N, 2) actions in physical units for every slot."""
    p = params
    v_cfg, r_cfg = cfg.vehicle, cfg.robot
    iv = batch.is_vehicle
    active = state.active
    pos, hd, v = state.pos_m, state.heading_rad, state.speed_mps
    c, s = torch.cos(hd), torch.sin(hd)
    # Relative geometry in each agent's frame: (B, N, N), partner j seen from i.
    d = pos[:, None, :, :] - pos[:, :, None, :]
    dx = c[..., None] * d[..., 0] + s[..., None] * d[..., 1]
    dy = -s[..., None] * d[..., 0] + c[..., None] * d[..., 1]
    vel = v[..., None] * torch.stack((c, s), -1)
    dvel = vel[:, None, :, :] - vel[:, :, None, :]
    dvx = c[..., None] * dvel[..., 0] + s[..., None] * dvel[..., 1]
    dvy = -s[..., None] * dvel[..., 0] + c[..., None] * dvel[..., 1]
    half = batch.half_extent_m
    n = iv.shape[0]
    partner = active[:, None, :] & active[:, :, None] & ~torch.eye(n, dtype=torch.bool)

    # --- vehicles: steering
    unit = batch.route_unit
    rel = pos - batch.entry_xy_m
    e_y = unit[..., 0] * rel[..., 1] - unit[..., 1] * rel[..., 0]
    e_psi = wrap_angle(hd - batch.route_heading_rad)
    steer = (-p.k_lateral * e_y - p.k_heading * e_psi).clamp(-v_cfg.steer_max_rad, v_cfg.steer_max_rad)

    # --- vehicles: leader for the IDM
    band = half[None, :, None, 1] + half[None, None, :, 1] + p.band_margin_m  # (1, N, N)
    gap_now = dx - half[None, :, None, 0] - half[None, None, :, 0]
    ahead_now = (dx > 0) & (dy.abs() < band)
    v_safe = v.clamp_min(1.0)[..., None]
    t_arrive = (gap_now.clamp_min(0.0) / v_safe).clamp_max(p.prediction_s)
    dy_then = dy + dvy * t_arrive
    # The partner crosses the band sometime before the vehicle gets there, or is in it then.
    crossing = (dy.sign() != dy_then.sign()) | (dy_then.abs() < band)
    robot_partner = ~iv[None, None, :]
    ahead = partner & (dx > 0) & (ahead_now | (robot_partner & crossing))
    gap = torch.where(ahead, gap_now, math.inf).amin(-1).clamp_min(0.1)
    lead = torch.where(ahead, gap_now, math.inf).argmin(-1, keepdim=True)
    closing = -torch.gather(dvx, -1, lead)[..., 0]
    closing = torch.where(torch.isfinite(gap), closing, 0.0)
    a_max, b_c = p.idm_accel_mps2, p.idm_brake_mps2
    s_star = p.idm_min_gap_m + v * p.idm_headway_s + v * closing / (2 * math.sqrt(a_max * b_c))
    idm = a_max * (1 - (v / v_cfg.speed_max_mps) ** 4 - (s_star.clamp_min(0.0) / gap) ** 2)
    accel_v = idm.clamp(v_cfg.accel_min_mps2, v_cfg.accel_max_mps2)

    # --- robots
    y, vy = pos[..., 1], v * s
    on_road = y.abs() <= ROAD_EDGE_Y_M + 0.6
    toward_road = (y * vy) < 0
    dist_to_road = torch.where(toward_road, (y.abs() - ROAD_EDGE_Y_M - 0.6).clamp_min(0.0), math.inf)
    stop_dist = v.square() / (2 * -r_cfg.accel_min_mps2) + 0.4
    near_entry = ~on_road & toward_road & (dist_to_road <= stop_dist + 0.3)
    # Vehicles due at the robot's crossing: x of the robot against each vehicle's x and speed.
    xv = pos[..., 0]
    along = (xv[:, :, None] - xv[:, None, :]) * c[:, None, :]  # (B, N robot, N vehicle): ahead of vehicle j
    t_due = along / v.clamp_min(0.5)[:, None, :]
    threat = partner & iv[None, None, :] & (along > -3.0) & (t_due < p.yield_time_s)
    must_yield = near_entry & threat.any(-1)
    robot_ahead = partner & robot_partner & (dx > 0) & (dx < p.robot_gap_m + 0.7) & (dy.abs() < 0.9)
    # At corridor crossings the robot in the higher slot gives way to one close in front of it.
    idx = torch.arange(n)
    gives_way = idx[None, None, :] < idx[None, :, None]
    crossing_robot = partner & robot_partner & gives_way & (dx > 0) & (dx < 2.2) & (dy.abs() < 1.6)
    brake_r = must_yield | robot_ahead.any(-1) | crossing_robot.any(-1)
    accel_r = torch.where(brake_r, r_cfg.accel_min_mps2, r_cfg.accel_max_mps2)

    accel = torch.where(iv, accel_v, accel_r)
    steer = torch.where(iv, steer, 0.0)
    return torch.stack((accel, steer), -1) * active[..., None]
