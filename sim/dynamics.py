"""Agent dynamics, batched over (B, N).

Vehicles: kinematic bicycle referenced at the centre of the box, with the slip angle beta
(Rajamani, Vehicle Dynamics and Control, 2nd ed., sec. 2.2; Kong et al., IV 2015):

    beta = atan(l_r / (l_f + l_r) * tan(delta)),   l_f = l_r = wheelbase / 2
    x' = v cos(psi + beta),  y' = v sin(psi + beta),  psi' = v / l_r * sin(beta),  v' = a

Robots move along their corridor: s' = v, v' = a, and the pose is p(route, s) (paper Eq. 5).

Discretisation over dt, the same for both classes: the speed is integrated first and clamped
to [0, v_max], ``v+ = clip(v + a dt, 0, v_max)``; positions use the mean speed
``v_m = (v + v+) / 2``; the vehicle's heading uses the midpoint rule,
``psi+ = psi + v_m / l_r sin(beta) dt`` and the position moves along ``psi_m + beta`` with
``psi_m = (psi + psi+) / 2``. The realised acceleration is ``(v+ - v) / dt``.
"""

from __future__ import annotations

import torch


def vehicle_step(
    pos_m: torch.Tensor,
    heading_rad: torch.Tensor,
    speed_mps: torch.Tensor,
    accel_mps2: torch.Tensor,
    steer_rad: torch.Tensor,
    wheelbase_m: float,
    speed_max_mps: float,
    dt_s: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the kinematic bicycle. Shapes (...), positions (..., 2). Returns pos, heading, speed."""
    l_r = 0.5 * wheelbase_m
    beta = torch.atan(0.5 * torch.tan(steer_rad))
    v_next = (speed_mps + accel_mps2 * dt_s).clamp(0.0, speed_max_mps)
    v_mid = 0.5 * (speed_mps + v_next)
    heading_next = heading_rad + v_mid / l_r * torch.sin(beta) * dt_s
    course = 0.5 * (heading_rad + heading_next) + beta
    step = v_mid * dt_s
    pos_next = pos_m + torch.stack((step * torch.cos(course), step * torch.sin(course)), dim=-1)
    return pos_next, heading_next, v_next


def path_step(
    s_m: torch.Tensor, speed_mps: torch.Tensor, accel_mps2: torch.Tensor, speed_max_mps: float, dt_s: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of motion along a path. Returns s, speed."""
    v_next = (speed_mps + accel_mps2 * dt_s).clamp(0.0, speed_max_mps)
    return s_m + 0.5 * (speed_mps + v_next) * dt_s, v_next


def path_pose(entry_xy_m: torch.Tensor, route_heading_rad: torch.Tensor, s_m: torch.Tensor) -> torch.Tensor:
    """Position on a straight route at arc length s from the entry: (..., 2)."""
    return entry_xy_m + s_m[..., None] * torch.stack(
        (torch.cos(route_heading_rad), torch.sin(route_heading_rad)), dim=-1
    )
