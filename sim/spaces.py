"""Action and observation layouts per agent class, and normalised action units.

Actions are stored as (..., 2) tensors in physical units: vehicles (acceleration m/s^2,
steering angle rad), robots (acceleration m/s^2, unused). Learning and the safety layers work in
normalised units, the affine map of each bound interval onto [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium
import numpy as np
import torch

from sim.config import SimConfig

PROPRIO_FEATURES = (
    "active",
    "is_vehicle",
    "is_robot",
    "speed_frac",
    "accel_frac",
    "route_progress",
    "lane_offset",
    "heading_error",
    "prev_action_0",
    "prev_action_1",
    "x_frac",
    "y_frac",
    "cos_heading",
    "sin_heading",
)
"""Proprioception, one entry per feature (DESIGN.md section 3)."""
OBJECT_FEATURES = ("valid", "dx", "dy", "dvx", "dvy", "cos_dheading", "sin_dheading", "is_vehicle", "gap")
"""Per object of the k-nearest list, in the ego frame, scaled to about [-1, 1]."""
ENCOUNTER_FEATURES = ("closeness", "tcpa", "cpa_closeness")
"""Appended per object when ``SimConfig.encounter_features`` is on, each in [0, 1]: exp(-gap / 2 m)
(resolves the last metres, which gap / 30 m squeezes into 0.07), the time to the closest point of
approach under constant velocities / 8 s (clipped to [0, 8] s; 0 when separating), and
exp(-clearance / 2 m) at that point (clearance: centre distance less both bounding radii)."""

CROSSING_FEATURES = ("crosses", "crossing_lead", "crossing_dist")
"""Appended per object (after the encounter features) when ``SimConfig.crossing_features`` is on: 1 where
the ego's and the other's heading lines cross ahead of both within the object range and at more than
``sim.sensors.CROSSING_MIN_SIN`` of an angle, else 0 (and the other two 0); the other's time to that point
less the ego's (each distance over the speed, at least ``sim.sensors.CROSSING_MIN_SPEED_MPS``) / 8 s,
clipped to [-1, 1], positive when the ego gets there first; and the ego's distance to it / range."""

CLOCK_FEATURE = "time_left"
"""Appended last when ``SimConfig.clock_feature`` is on: (episode limit - t) / episode limit."""


def object_features(cfg: SimConfig) -> tuple[str, ...]:
    """The per-object feature names of the observation under ``cfg``."""
    return (
        OBJECT_FEATURES
        + (ENCOUNTER_FEATURES if cfg.encounter_features else ())
        + (CROSSING_FEATURES if cfg.crossing_features else ())
    )


@dataclass(frozen=True)
class ActionSpec:
    """Bounds of one class's action, physical units."""

    low: tuple[float, ...]
    high: tuple[float, ...]

    @property
    def dim(self) -> int:
        return len(self.low)

    def bounds(self, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.tensor(self.low, dtype=dtype), torch.tensor(self.high, dtype=dtype)


def action_specs(cfg: SimConfig) -> dict[str, ActionSpec]:
    v, r = cfg.vehicle, cfg.robot
    return {
        "vehicle": ActionSpec((v.accel_min_mps2, -v.steer_max_rad), (v.accel_max_mps2, v.steer_max_rad)),
        "robot": ActionSpec((r.accel_min_mps2,), (r.accel_max_mps2,)),
    }


def slot_action_bounds(cfg: SimConfig, is_vehicle: torch.Tensor, dtype=torch.float32):
    """Per-slot (N, 2) lower and upper action bounds; a robot's unused component is [0, 0]."""
    v, r = cfg.vehicle, cfg.robot
    lo_v = torch.tensor([v.accel_min_mps2, -v.steer_max_rad], dtype=dtype)
    hi_v = torch.tensor([v.accel_max_mps2, v.steer_max_rad], dtype=dtype)
    lo_r = torch.tensor([r.accel_min_mps2, 0.0], dtype=dtype)
    hi_r = torch.tensor([r.accel_max_mps2, 0.0], dtype=dtype)
    iv = is_vehicle[:, None]
    return torch.where(iv, lo_v, lo_r), torch.where(iv, hi_v, hi_r)


def slot_speed_max(cfg: SimConfig, is_vehicle: torch.Tensor, dtype=None) -> torch.Tensor:
    """Each slot's top speed (m/s), shaped as ``is_vehicle``; ``dtype`` None: torch's default."""
    vmax = torch.where(is_vehicle, cfg.vehicle.speed_max_mps, cfg.robot.speed_max_mps)
    return vmax if dtype is None else vmax.to(dtype)


def normalize_action(action: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Physical -> normalised units; components with low == high map to 0."""
    span = high - low
    safe = torch.where(span > 0, span, torch.ones_like(span))
    return torch.where(span > 0, 2.0 * (action - low) / safe - 1.0, torch.zeros_like(action))


def denormalize_action(a_norm: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Normalised -> physical units."""
    return low + (a_norm + 1.0) * 0.5 * (high - low)


def obs_dim(cfg: SimConfig) -> int:
    n = len(PROPRIO_FEATURES) + cfg.k_nearest * len(object_features(cfg)) + cfg.lidar_beams
    return n + int(cfg.clock_feature)


def observation_space(cfg: SimConfig) -> gymnasium.spaces.Box:
    """The same layout for both classes: proprioception, object list, LiDAR (then the clock, if on)."""
    return gymnasium.spaces.Box(-np.inf, np.inf, shape=(obs_dim(cfg),), dtype=np.float32)


def action_space(cfg: SimConfig, kind: str) -> gymnasium.spaces.Box:
    spec = action_specs(cfg)[kind]
    return gymnasium.spaces.Box(
        np.array(spec.low, dtype=np.float32), np.array(spec.high, dtype=np.float32), dtype=np.float32
    )
