"""Reward terms of DESIGN.md section 4 (paper Eq. 6), each returned on its own.

    R_i = r_goal + r_time + r_comfort + r_proximity (+ the collision and off-road penalties)

- r_goal = w_goal on the step the agent reaches its goal; logged as ``goal``. Its dense part,
  logged as ``progress``, is w_progress * (s_t+1 - s_t) / L: potential-based shaping with the
  fraction of the route done as the potential.
- Lane keeping (vehicles), logged as ``lane``: w_lane * (|d_t| - |d_t+1|) / lane width, with d the
  lateral offset from the entry lane's centre line; potential-based shaping like ``progress``.
- r_time = -w_time on every active step.
- r_comfort = -w_comfort * sum_c ((a_t,c - a_{t-1},c) / 2)^2 in normalised action units
  (a jerk penalty: the change of the command over one step, scaled so that a full swing is 1).
- r_proximity = -w_prox * sum_j w_type(i, j) * relu(1 - d_ij / d_safe,type)^2 with d_ij the
  signed distance between footprints; vehicle-robot pairs weigh most.
- r_collision = -w_collision and r_offroad = -w_offroad on the step the agent ends so, and
  r_timeout = -w_timeout on the last step of the episode to each agent still on its way.
"""

from __future__ import annotations

import torch

from sim.config import RewardConfig

TERMS = ("goal", "progress", "lane", "time", "comfort", "proximity", "collision", "offroad", "timeout")


def pair_weights(is_vehicle: torch.Tensor, cfg: RewardConfig, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, N) proximity weights and safe distances by pair type."""
    vi, vj = is_vehicle[:, None], is_vehicle[None, :]
    vv, rr = vi & vj, ~vi & ~vj
    w = torch.where(vv, cfg.proximity_vv, torch.where(rr, cfg.proximity_rr, cfg.proximity_vr))
    d = torch.where(vv, cfg.safe_distance_vv_m, torch.where(rr, cfg.safe_distance_rr_m, cfg.safe_distance_vr_m))
    return w.to(dtype), d.to(dtype)


def reward_terms(
    cfg: RewardConfig,
    active: torch.Tensor,
    action_norm: torch.Tensor,
    prev_action_norm: torch.Tensor,
    pair_sd: torch.Tensor,
    pair_active: torch.Tensor,
    weights: torch.Tensor,
    safe_m: torch.Tensor,
    finished: torch.Tensor,
    collided: torch.Tensor,
    offroad: torch.Tensor,
    progress_frac: torch.Tensor | None = None,
    lane_gain: torch.Tensor | None = None,
    timed_out: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Per-agent terms, each (B, N); zero for agents that were not active this step.

    Args:
        active: (B, N) agents that acted this step.
        action_norm, prev_action_norm: (B, N, 2) commands in normalised units.
        pair_sd: (B, N, N) signed distances after the step; pair_active: (B, N, N) both active.
        weights, safe_m: (N, N) from ``pair_weights``.
        finished, collided, offroad: (B, N) events of this step.
        progress_frac: (B, N) fraction of the route covered in this step (zero if not given).
        lane_gain: (B, N) decrease of |lateral offset| / lane width in this step (vehicles; zero
            for robots and if not given).
        timed_out: (B, N) agents the episode limit ends on this step (none if not given).
    """
    dtype = pair_sd.dtype
    act = active.to(dtype)
    jerk = (0.5 * (action_norm - prev_action_norm)).square().sum(-1)
    closeness = torch.relu(1.0 - pair_sd / safe_m).square() * weights
    closeness = torch.where(pair_active, closeness, 0.0).sum(-1)
    return {
        "goal": cfg.goal * finished.to(dtype),
        "progress": cfg.progress * (progress_frac * act if progress_frac is not None else torch.zeros_like(act)),
        "lane": cfg.lane_keeping * (lane_gain * act if lane_gain is not None else torch.zeros_like(act)),
        "time": -cfg.time_per_step * act,
        "comfort": -cfg.comfort * jerk * act,
        "proximity": -cfg.proximity * closeness * act,
        "collision": -cfg.collision * collided.to(dtype),
        "offroad": -cfg.offroad * offroad.to(dtype),
        "timeout": -cfg.timeout * (timed_out.to(dtype) if timed_out is not None else torch.zeros_like(act)),
    }
