"""Sensing: a 360-degree 2D LiDAR, proprioception and a k-nearest object list.

Everything is batched over (B, N) and computed for every slot; inactive observers get zeros.
"""

from __future__ import annotations

import math

import torch

from sim.config import SimConfig
from sim.geometry import lateral_offset, ray_box_distance, signed_distance, wrap_angle
from sim.map import LANE_WIDTH_M, ROAD_EDGE_Y_M, ROAD_HALF_LENGTH_M
from sim.spaces import normalize_action, object_features, slot_speed_max


def beam_offsets(n_beams: int, dtype=torch.float32) -> torch.Tensor:
    """(R,) beam angles in the ego frame, evenly over 360 degrees starting straight ahead."""
    return torch.arange(n_beams, dtype=dtype) * (2.0 * math.pi / max(n_beams, 1))


def lidar_scan(
    pos_m: torch.Tensor,
    heading_rad: torch.Tensor,
    half_extent_m: torch.Tensor,
    active: torch.Tensor,
    n_beams: int,
    range_m: float,
    road_edge_y_m: float = ROAD_EDGE_Y_M,
    road_half_length_m: float = ROAD_HALF_LENGTH_M,
) -> torch.Tensor:
    """Ranges of each agent's beams to other active footprints and to the road edges.

    Args:
        pos_m: (B, N, 2) centres; heading_rad: (B, N); half_extent_m: (N, 2); active: (B, N).

    Returns:
        (B, N, R) range in m, ``range_m`` where nothing is hit.
    """
    b, n = heading_rad.shape
    ang = heading_rad[..., None] + beam_offsets(n_beams, pos_m.dtype)  # (B, N, R)
    rc, rs = torch.cos(ang), torch.sin(ang)
    hits = ray_box_distance(
        pos_m[:, :, None, :],
        rc[:, :, None, :],
        rs[:, :, None, :],
        pos_m[:, None, :, :],
        heading_rad[:, None, :],
        half_extent_m[None, None, :, :],
    )  # (B, N, N, R)
    blind = ~active[:, None, :] | torch.eye(n, dtype=torch.bool, device=pos_m.device)
    hits = hits.masked_fill(blind[..., None], math.inf).amin(dim=2)  # (B, N, R)
    # Road edges: the lines y = +-edge for |x| <= half length.
    oy, ox = pos_m[..., 1:2], pos_m[..., 0:1]
    safe_rs = torch.where(rs == 0.0, torch.finfo(rs.dtype).tiny, rs)
    for edge in (road_edge_y_m, -road_edge_y_m):
        t = (edge - oy) / safe_rs
        x_hit = ox + t * rc
        ok = (t > 0.0) & (x_hit.abs() <= road_half_length_m)
        hits = torch.minimum(hits, torch.where(ok, t, math.inf))
    return hits.clamp_max(range_m)


def proprioception(state, batch, cfg: SimConfig, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """(B, N, 14) features in the order of ``sim.spaces.PROPRIO_FEATURES``."""
    iv = batch.is_vehicle.expand_as(state.speed_mps)
    vmax = slot_speed_max(cfg, iv)
    amax = torch.where(iv, -cfg.vehicle.accel_min_mps2, -cfg.robot.accel_min_mps2)
    # Lateral offset from the entry lane, positive to the left of travel (vehicles only).
    lateral = lateral_offset(state.pos_m, batch.entry_xy_m, batch.route_unit)
    lane_offset = torch.where(iv, lateral / LANE_WIDTH_M, 0.0)
    heading_err = torch.where(iv, wrap_angle(state.heading_rad - batch.route_heading_rad), 0.0)
    prev = normalize_action(state.prev_action, low, high)
    feats = torch.stack(
        (
            state.active.to(state.speed_mps.dtype),
            iv.to(state.speed_mps.dtype),
            (~iv).to(state.speed_mps.dtype),
            state.speed_mps / vmax,
            state.accel_mps2 / amax,
            state.s_m / batch.route_length_m,
            lane_offset,
            heading_err,
            prev[..., 0],
            prev[..., 1],
            state.pos_m[..., 0] / ROAD_HALF_LENGTH_M,
            state.pos_m[..., 1] / 11.0,
            torch.cos(state.heading_rad),
            torch.sin(state.heading_rad),
        ),
        dim=-1,
    )
    return feats


APPROACH_HORIZON_S = 3.0
"""Look-ahead of the ``approach`` ranking of the object list, s."""


def nearest_partners(
    pos_m: torch.Tensor,
    active: torch.Tensor,
    k: int,
    range_m: float = math.inf,
    vel_mps: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest other active agents of each agent, by centre distance.

    Args:
        pos_m: (B, N, 2) centres; active: (B, N); k <= N - 1.
        vel_mps: (B, N, 2) velocities. Given, the partners are ranked by their closest centre
            distance over the next ``APPROACH_HORIZON_S`` under constant velocities instead of by
            the distance now (``SimConfig.object_ranking = "approach"``); ``range_m`` still
            applies to the distance now.

    Returns:
        idx (B, N, k) partner slots, nearest first, and valid (B, N, k): the partner is active,
        within ``range_m`` and not the agent itself (slots beyond the available partners are
        invalid).
    """
    n = active.shape[-1]
    rel = pos_m[:, None, :, :] - pos_m[:, :, None, :]  # (B, N, N, 2): partner j relative to ego i
    dist = rel.norm(dim=-1)  # (B, N, N)
    eligible = active[:, None, :] & active[:, :, None] & (dist <= range_m)
    eligible &= ~torch.eye(n, dtype=torch.bool, device=dist.device)
    key = dist
    if vel_mps is not None:
        dv = vel_mps[:, None, :, :] - vel_mps[:, :, None, :]
        speed2 = dv.square().sum(-1)
        t_star = (-(rel * dv).sum(-1) / speed2.clamp_min(1e-9)).clamp(0.0, APPROACH_HORIZON_S)
        key = (rel + dv * t_star[..., None]).norm(dim=-1)
    near_d, idx = torch.topk(torch.where(eligible, key, math.inf), k, dim=-1, largest=False)
    return idx, torch.isfinite(near_d)


def gather_partners(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Values of the partners: x (B, N, ...) and idx (B, N, k) -> (B, N, k, ...)."""
    b, n, k = idx.shape
    flat = x[:, None].expand(b, n, *x.shape[1:])
    ix = idx.reshape(b, n, k, *([1] * (x.dim() - 2))).expand(b, n, k, *x.shape[2:])
    return torch.gather(flat, 2, ix)


ENCOUNTER_SCALE_M = 2.0
"""Length scale of the closeness features, m: about a robot's stopping distance plus its length."""
TCPA_HORIZON_S = 8.0


def encounter_features(
    rel_m: torch.Tensor, dv_mps: torch.Tensor, gap_m: torch.Tensor, radii_m: torch.Tensor
) -> list[torch.Tensor]:
    """Closeness now, time to the closest point of approach (CPA) and clearance there.

    Under constant velocities the centre separation is ``rel + dv * t``; its minimum over t >= 0 is
    at ``t* = clip(-rel . dv / |dv|^2, 0, TCPA_HORIZON_S)``. The clearance there is the centre
    distance less ``radii_m`` (the sum of both bounding radii, so it is conservative).

    Args:
        rel_m, dv_mps: (..., 2) the other's position and velocity relative to the ego.
        gap_m: (...) signed footprint distance now; radii_m: broadcastable to gap_m.

    Returns:
        [exp(-gap+ / s), t* / horizon, exp(-clearance+ / s)] with s = ``ENCOUNTER_SCALE_M``.
    """
    speed2 = dv_mps.square().sum(-1)
    t_star = -(rel_m * dv_mps).sum(-1) / speed2.clamp_min(1e-9)
    t_star = torch.where(speed2 > 1e-9, t_star, 0.0).clamp(0.0, TCPA_HORIZON_S)
    at_cpa = (rel_m + dv_mps * t_star[..., None]).norm(dim=-1)
    clearance = (at_cpa - radii_m).clamp_min(0.0)
    return [
        torch.exp(-gap_m.clamp_min(0.0) / ENCOUNTER_SCALE_M),
        t_star / TCPA_HORIZON_S,
        torch.exp(-clearance / ENCOUNTER_SCALE_M),
    ]


CROSSING_MIN_SIN = 0.25
"""Heading lines closer to parallel than this (|sin| of the angle between them, about 14 degrees) are
taken not to cross: followers, oncoming traffic and agents side by side."""
CROSSING_MIN_SPEED_MPS = 0.5
"""Speed floor of the crossing times, m/s: a standing agent is timed as if it crept at this speed."""


def crossing_features(
    rel_m: torch.Tensor,
    ego_heading_rad: torch.Tensor,
    other_heading_rad: torch.Tensor,
    ego_speed_mps: torch.Tensor,
    other_speed_mps: torch.Tensor,
    range_m: float,
) -> list[torch.Tensor]:
    """Where the two heading lines cross, and who gets there first at the present speeds.

    The ego is at 0 heading along u, the other at ``rel`` heading along w. The lines cross where
    u d_ego = rel + w d_other, so d_ego = (rel x w) / (u x w) and d_other = (rel x u) / (u x w).

    Args:
        rel_m: (..., 2) the other's position relative to the ego (world frame).
        ego_heading_rad, other_heading_rad, ego_speed_mps, other_speed_mps: (...) broadcastable.
        range_m: crossing points farther than this from either agent do not count.

    Returns:
        [crosses, lead, d_ego / range] as in ``sim.spaces.CROSSING_FEATURES``; lead is
        (t_other - t_ego) / ``TCPA_HORIZON_S`` clipped to [-1, 1].
    """
    ux, uy = torch.cos(ego_heading_rad), torch.sin(ego_heading_rad)
    wx, wy = torch.cos(other_heading_rad), torch.sin(other_heading_rad)
    cross = ux * wy - uy * wx
    safe = torch.where(cross.abs() > CROSSING_MIN_SIN, cross, torch.ones_like(cross))
    d_ego = (rel_m[..., 0] * wy - rel_m[..., 1] * wx) / safe
    d_other = (rel_m[..., 0] * uy - rel_m[..., 1] * ux) / safe
    crosses = (
        (cross.abs() > CROSSING_MIN_SIN) & (d_ego >= 0) & (d_other >= 0) & (d_ego <= range_m) & (d_other <= range_m)
    )
    t_ego = d_ego / ego_speed_mps.clamp_min(CROSSING_MIN_SPEED_MPS)
    t_other = d_other / other_speed_mps.clamp_min(CROSSING_MIN_SPEED_MPS)
    lead = ((t_other - t_ego) / TCPA_HORIZON_S).clamp(-1.0, 1.0)
    zero = torch.zeros_like(lead)
    return [crosses.to(lead.dtype), torch.where(crosses, lead, zero), torch.where(crosses, d_ego / range_m, zero)]


def object_list(state, batch, cfg: SimConfig) -> torch.Tensor:
    """(B, N, k, F) the k nearest active agents within range (``cfg.object_ranking``), in the ego frame.

    Features as in ``sim.spaces.object_features(cfg)``: valid flag, relative position / range,
    relative velocity / 14 m/s, relative heading (cos, sin), class, signed gap / range, then (with
    ``cfg.encounter_features``) the encounter features of ``encounter_features``, then (with
    ``cfg.crossing_features``) those of ``crossing_features``.
    """
    b, n = state.speed_mps.shape
    k = min(cfg.k_nearest, n - 1)
    dtype = state.pos_m.dtype
    n_feat = len(object_features(cfg))
    if k <= 0:
        return torch.zeros(b, n, cfg.k_nearest, n_feat, dtype=dtype)
    vel = state.speed_mps[..., None] * torch.stack((torch.cos(state.heading_rad), torch.sin(state.heading_rad)), -1)
    rank_vel = vel if cfg.object_ranking == "approach" else None
    idx, valid = nearest_partners(state.pos_m, state.active, k, cfg.object_range_m, rank_vel)

    def gather(x):
        return gather_partners(x, idx)

    c, s = torch.cos(state.heading_rad)[..., None], torch.sin(state.heading_rad)[..., None]
    rel = gather(state.pos_m) - state.pos_m[:, :, None, :]
    dv = gather(vel) - vel[:, :, None, :]
    other_heading = gather(state.heading_rad)
    other_vehicle = batch.is_vehicle[idx]
    gap = signed_distance(
        state.pos_m[:, :, None, :],
        state.heading_rad[..., None],
        batch.half_extent_m[None, :, None, :],
        gather(state.pos_m),
        other_heading,
        batch.half_extent_m[idx],
    )
    cols = [
        valid.to(dtype),
        (c * rel[..., 0] + s * rel[..., 1]) / cfg.object_range_m,
        (-s * rel[..., 0] + c * rel[..., 1]) / cfg.object_range_m,
        (c * dv[..., 0] + s * dv[..., 1]) / 14.0,
        (-s * dv[..., 0] + c * dv[..., 1]) / 14.0,
        torch.cos(other_heading - state.heading_rad[..., None]),
        torch.sin(other_heading - state.heading_rad[..., None]),
        other_vehicle.to(dtype),
        gap / cfg.object_range_m,
    ]
    if cfg.encounter_features:
        radius = batch.half_extent_m.norm(dim=-1)  # (N,) bounding-circle radii
        cols += encounter_features(rel, dv, gap, radius[None, :, None] + radius[idx])
    if cfg.crossing_features:
        cols += crossing_features(
            rel,
            state.heading_rad[..., None],
            other_heading,
            state.speed_mps[..., None],
            gather(state.speed_mps),
            cfg.object_range_m,
        )
    feats = torch.stack(cols, dim=-1)
    feats = torch.where(valid[..., None], feats, 0.0)
    if k < cfg.k_nearest:
        feats = torch.cat((feats, torch.zeros(b, n, cfg.k_nearest - k, n_feat, dtype=dtype)), dim=2)
    return feats
