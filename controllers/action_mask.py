"""AM-MAPPO's action masking (DESIGN.md section 6): a discrete action set per class, and a
constant-velocity prediction that forbids actions predicted to collide.

For each agent and each candidate action held for ``horizon`` steps, the ego is rolled out with
its true dynamics (bicycle or path motion) while the k nearest other agents move at constant
velocity. Footprints are covered by discs: three along a vehicle, one for a robot. A candidate
is forbidden when any ego disc comes within ``margin_m`` of any other disc at a checked step.
When every candidate is forbidden the agent brakes fully (steering straight), which is always
in the set.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from sim.config import SimConfig
from sim.dynamics import vehicle_step
from sim.sensors import gather_partners, nearest_partners

VEHICLE_ACCELS = (-8.0, -4.0, -2.0, 0.0, 1.5, 3.0)
VEHICLE_STEERS = (-0.1, 0.0, 0.1)
ROBOT_ACCELS = (-1.0, 0.0, 1.0)


def vehicle_actions() -> torch.Tensor:
    """(18, 2) physical (accel, steer); index 3 of the steers-major order is full brake, straight."""
    return torch.tensor(list(itertools.product(VEHICLE_ACCELS, VEHICLE_STEERS)))


def robot_actions() -> torch.Tensor:
    """(3, 2) physical (accel, 0)."""
    return torch.tensor([[a, 0.0] for a in ROBOT_ACCELS])


VEHICLE_BRAKE_INDEX = 1  # (-8.0, 0.0)
ROBOT_BRAKE_INDEX = 0


@dataclass(frozen=True)
class MaskParams:
    horizon: int = 12
    """Steps predicted (1.2 s)."""
    check_every: int = 2
    """Check every n-th predicted step."""
    k_nearest: int = 6
    margin_m: float = 0.3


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
    """Valid-action masks: (B, Nv, 18) for vehicles and (B, Nr, 3) for robots."""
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

    def forbidden(ego_pos, ego_hd, t_s, rows):
        """ego_pos (B, n', K, 2), ego_hd (B, n', K) at time t_s; rows: slot slice of the egos."""
        e_dir = torch.stack((torch.cos(ego_hd), torch.sin(ego_hd)), -1)
        e_disc = ego_pos[..., None, :] + off[rows][None, :, None, :, None] * e_dir[..., None, :]  # (B,n',K,3,2)
        op = o_pos[:, rows] + o_vel[:, rows] * t_s  # (B, n', k, 2)
        o_disc = op[..., None, :] + o_off[:, rows][..., None] * o_dir[:, rows][..., None, :]  # (B,n',k,3,2)
        gap = (e_disc[:, :, :, None, :, None, :] - o_disc[:, :, None, :, None, :, :]).norm(dim=-1)
        reach = rad[rows][None, :, None, None, None, None] + o_rad[:, rows][:, :, None, :, None, None] + params.margin_m
        hit = (gap < reach).flatten(-2).any(-1)  # (B, n', K, k)
        return (hit & near_ok[:, rows][:, :, None, :]).any(-1)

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
                bad = bad | forbidden(pos, hd, step * cfg.dt_s, rows)
        masks.append(~bad)
    return masks[0], masks[1]
