"""Ground-truth safety cost from the simulator, the regression target of DMPS's critic.

For agent i with partners j (both active), with d_ij the exact signed distance between
footprints and the pair-type weights and safe distances of ``sim.reward.pair_weights``:

    cost_i = max_j  w_ij * relu(1 - d_ij / d_safe,ij)

It is 0 when every partner is beyond its safe distance, w_ij when the footprints touch, and
larger on overlap. Vehicle-robot pairs weigh most (asymmetric vulnerability).

The ``closing`` variant weighs each pair by how fast agent i itself moves towards j,

    kappa_ij = clip(v_i . (p_j - p_i) / |p_j - p_i| / v_ref,i, 0, 1),   v_ref,i = half its top speed,

so a partner behind (a follower) or beside costs nothing, and braking or turning away never raises
the cost. With the others' motion held fixed (how DMPS's targets are made), the plain separation
cost rewards running away from followers; this one points the correction at what lies ahead.
"""

from __future__ import annotations

import torch

from sim.config import RewardConfig
from sim.geometry import pairwise_signed_distance
from sim.reward import pair_weights


def safety_cost(
    pos_m: torch.Tensor,
    heading_rad: torch.Tensor,
    half_extent_m: torch.Tensor,
    active: torch.Tensor,
    is_vehicle: torch.Tensor,
    cfg: RewardConfig | None = None,
) -> torch.Tensor:
    """(B, N) separation-based cost of each agent's current situation (0 for inactive agents)."""
    cfg = cfg or RewardConfig()
    w, d_safe = pair_weights(is_vehicle, cfg, pos_m.dtype)
    sd = pairwise_signed_distance(pos_m, heading_rad, half_extent_m)  # (B, N, N)
    return cost_from_distances(sd, active[:, :, None] & active[:, None, :], w, d_safe)


def cost_from_distances(sd: torch.Tensor, both: torch.Tensor, w: torch.Tensor, d_safe: torch.Tensor) -> torch.Tensor:
    """The cost from precomputed (B, N, N) signed distances and the mask of active pairs."""
    return torch.where(both, w * torch.relu(1.0 - sd / d_safe), 0.0).amax(-1)


def closing_factor(rel_m: torch.Tensor, vel_mps: torch.Tensor, v_ref_mps: torch.Tensor) -> torch.Tensor:
    """kappa of the module doc for the other at ``rel_m`` (..., 2) from an agent moving at ``vel_mps``
    (broadcastable to rel_m), with ``v_ref_mps`` broadcastable to the result."""
    toward = (vel_mps * rel_m).sum(-1) / rel_m.norm(dim=-1).clamp_min(1e-6)
    return (toward / v_ref_mps).clamp(0.0, 1.0)


def closing_weights(pos_m: torch.Tensor, vel_mps: torch.Tensor, v_ref_mps: torch.Tensor) -> torch.Tensor:
    """(B, N, N) kappa_ij of the module doc. pos_m, vel_mps: (B, N, 2); v_ref_mps: (N,)."""
    rel = pos_m[:, None, :, :] - pos_m[:, :, None, :]  # (B, i, j, 2): from i to j
    return closing_factor(rel, vel_mps[:, :, None, :], v_ref_mps[None, :, None])
