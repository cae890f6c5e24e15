"""Batched simulator state. Shape letters: B scenarios, N agent slots, R LiDAR beams.

Slots ``0 .. n_vehicles - 1`` hold vehicles and the rest hold robots, the same layout for every
scenario of a batch. A slot a scenario does not use stays ``EMPTY``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from sim.config import SimConfig
from sim.map import IntersectionMap
from sim.scenario import Scenario, spawn_pose
from sim.spaces import slot_speed_max

# Agent status codes.
WAITING, ACTIVE, FINISHED, COLLIDED, OFFROAD, EMPTY = 0, 1, 2, 3, 4, 5


def on_map_of(status: np.ndarray) -> np.ndarray:
    """(T, N) bool from (T, N) recorded status codes: the slot's footprint is on the map at that pose.

    It is while the slot is active, and at the one pose where it ended (finished, collided or off-road), so
    that an exact re-check sees the collision pose. A waiting, empty or earlier-ended slot is not."""
    ended = np.isin(status, (FINISHED, COLLIDED, OFFROAD))
    first_end = ended & ~np.vstack((np.zeros((1, ended.shape[1]), bool), ended[:-1]))
    return (status == ACTIVE) | first_end


def _slice_batch(obj, index):
    def cut(v):
        return v[index] if isinstance(v, torch.Tensor) and v.dim() > 0 else v

    return dataclasses.replace(
        obj, **{f.name: cut(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.metadata.get("batched", True)}
    )


def _batched(**kw):
    return dataclasses.field(metadata={"batched": True}, **kw)


def _shared(**kw):
    return dataclasses.field(metadata={"batched": False}, **kw)


@dataclass(frozen=True)
class ScenarioBatch:
    """What the scenarios fix for the whole episode."""

    is_vehicle: torch.Tensor = _shared()
    """(N,) bool, the slot's class."""
    half_extent_m: torch.Tensor = _shared()
    """(N, 2) half length and half width, m."""
    present: torch.Tensor = _batched()
    """(B, N) bool, the slot holds an agent."""
    spawn_t_s: torch.Tensor = _batched()
    """(B, N) scheduled spawn time, s (+inf for empty slots)."""
    route: torch.Tensor = _batched()
    """(B, N) long, lane index (vehicles) or corridor index (robots)."""
    entry_xy_m: torch.Tensor = _batched()
    """(B, N, 2) entry position, m."""
    route_heading_rad: torch.Tensor = _batched()
    """(B, N) direction of travel along the route, rad."""
    route_length_m: torch.Tensor = _batched()
    """(B, N) route length, m."""
    lane_y_m: torch.Tensor = _batched()
    """(B, N) centre line y of the entry lane, m (0 for robots)."""
    init_speed_mps: torch.Tensor = _batched()
    """(B, N) initial speed, m/s."""
    free_flow_s: torch.Tensor = _batched()
    """(B, N) route length / maximum speed, s."""
    seed: torch.Tensor = _batched()
    """(B,) long, each scenario's seed."""

    @property
    def route_unit(self) -> torch.Tensor:
        """(B, N, 2) unit vector of travel."""
        return torch.stack((torch.cos(self.route_heading_rad), torch.sin(self.route_heading_rad)), -1)

    def select(self, index) -> ScenarioBatch:
        return _slice_batch(self, index)


@dataclass(frozen=True)
class SimState:
    """The dynamic state, including the per-agent episode statistics the metrics need."""

    step: torch.Tensor = _batched()
    """(B,) long, steps taken; time is ``step * dt``."""
    status: torch.Tensor = _batched()
    """(B, N) int8 status code (WAITING, ACTIVE, FINISHED, COLLIDED, OFFROAD, EMPTY)."""
    pos_m: torch.Tensor = _batched()
    """(B, N, 2) box centre, m. For robots computed from (route, s)."""
    heading_rad: torch.Tensor = _batched()
    """(B, N) heading, rad."""
    speed_mps: torch.Tensor = _batched()
    """(B, N) speed along the heading, m/s, within the class's bounds."""
    s_m: torch.Tensor = _batched()
    """(B, N) progress along the route, m (robots: arc length along the corridor)."""
    accel_mps2: torch.Tensor = _batched()
    """(B, N) longitudinal acceleration realised over the last step, m/s^2."""
    prev_action: torch.Tensor = _batched()
    """(B, N, 2) last clipped command, physical units."""
    spawn_step: torch.Tensor = _batched()
    """(B, N) long, step at which the agent entered (-1 before)."""
    end_step: torch.Tensor = _batched()
    """(B, N) long, step at which the agent finished, collided or left the road (-1 before)."""
    hit_vv: torch.Tensor = _batched()
    """(B, N) bool, involved in a vehicle-vehicle collision."""
    hit_vr: torch.Tensor = _batched()
    """(B, N) bool, involved in a vehicle-robot collision."""
    hit_rr: torch.Tensor = _batched()
    """(B, N) bool, involved in a robot-robot collision."""
    energy_pos_j: torch.Tensor = _batched()
    """(B, N) battery energy drawn for traction, J (vehicles)."""
    energy_regen_j: torch.Tensor = _batched()
    """(B, N) battery energy recovered by braking, J (vehicles)."""
    distance_m: torch.Tensor = _batched()
    """(B, N) distance driven, m."""
    jerk_sq_sum: torch.Tensor = _batched()
    """(B, N) sum of squared longitudinal jerk over active steps, (m/s^3)^2."""
    jerk_count: torch.Tensor = _batched()
    """(B, N) number of jerk samples."""
    min_distance_m: torch.Tensor = _batched()
    """(B,) smallest signed distance between active footprints so far (robustness), m."""
    clipped: torch.Tensor = _batched()
    """(B,) long, action components clipped to their bounds so far."""

    @property
    def active(self) -> torch.Tensor:
        return self.status == ACTIVE

    def select(self, index) -> SimState:
        return _slice_batch(self, index)

    def validate(self, batch: ScenarioBatch, cfg: SimConfig) -> None:
        """Checks the invariants (finite values, speed bounds); for tests and API boundaries."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v.is_floating_point() and not torch.isfinite(v).all():
                raise ValueError(f"SimState.{f.name} holds non-finite values")
        vmax = slot_speed_max(cfg, batch.is_vehicle)
        if (self.speed_mps < 0).any() or (self.speed_mps > vmax + 1e-6).any():
            raise ValueError("SimState.speed_mps out of bounds")


def parked_position(n: int, dtype) -> torch.Tensor:
    """(N, 2) far-away positions for slots that are not on the map, spaced apart."""
    x = 1.0e4 + 20.0 * torch.arange(n, dtype=dtype)
    return torch.stack((x, torch.full_like(x, 1.0e4)), -1)


def build_batch(
    scenarios: list[Scenario],
    world: IntersectionMap,
    cfg: SimConfig,
    n_vehicles: int | None = None,
    n_robots: int | None = None,
    dtype=torch.float64,
) -> ScenarioBatch:
    """Lays B scenarios out on a common slot layout."""
    nv = max(len(s.vehicles) for s in scenarios) if n_vehicles is None else n_vehicles
    nr = max(len(s.robots) for s in scenarios) if n_robots is None else n_robots
    for s in scenarios:
        if len(s.vehicles) > nv or len(s.robots) > nr:
            raise ValueError(f"scenario has more agents than slots ({nv} vehicles, {nr} robots)")
    b, n = len(scenarios), nv + nr
    is_vehicle = torch.arange(n) < nv
    v, r = cfg.vehicle, cfg.robot
    half = torch.tensor(
        [[v.length_m / 2, v.width_m / 2]] * nv + [[r.length_m / 2, r.width_m / 2]] * nr, dtype=dtype
    ).reshape(n, 2)
    present = torch.zeros(b, n, dtype=torch.bool)
    spawn = torch.full((b, n), math.inf, dtype=dtype)
    route = torch.zeros(b, n, dtype=torch.long)
    entry = parked_position(n, dtype).expand(b, n, 2).clone()
    heading = torch.zeros(b, n, dtype=dtype)
    length = torch.ones(b, n, dtype=dtype)
    lane_y = torch.zeros(b, n, dtype=dtype)
    speed0 = torch.zeros(b, n, dtype=dtype)
    for bi, scen in enumerate(scenarios):
        for offset, group in ((0, scen.vehicles), (nv, scen.robots)):
            for k, spec in enumerate(group):
                j = offset + k
                (x, y), hd, ln = spawn_pose(spec, world)
                present[bi, j] = True
                spawn[bi, j] = spec.spawn_t_s
                route[bi, j] = spec.route
                entry[bi, j] = torch.tensor((x, y), dtype=dtype)
                heading[bi, j] = hd
                length[bi, j] = ln
                lane_y[bi, j] = world.lanes[spec.route].centre_y_m if spec.kind == "vehicle" else 0.0
                speed0[bi, j] = spec.speed_mps
    vmax = slot_speed_max(cfg, is_vehicle, dtype)
    return ScenarioBatch(
        is_vehicle=is_vehicle,
        half_extent_m=half,
        present=present,
        spawn_t_s=spawn,
        route=route,
        entry_xy_m=entry,
        route_heading_rad=heading,
        route_length_m=length,
        lane_y_m=lane_y,
        init_speed_mps=speed0,
        free_flow_s=length / vmax,
        seed=torch.tensor([s.seed for s in scenarios], dtype=torch.long),
    )


def initial_state(batch: ScenarioBatch) -> SimState:
    """Every agent waiting at step 0 (the caller then spawns those due at t = 0)."""
    b, n = batch.present.shape
    dtype = batch.spawn_t_s.dtype
    zeros = torch.zeros(b, n, dtype=dtype)
    status = torch.where(batch.present, WAITING, EMPTY).to(torch.int8)
    return SimState(
        step=torch.zeros(b, dtype=torch.long),
        status=status,
        pos_m=parked_position(n, dtype).expand(b, n, 2).clone(),
        heading_rad=zeros.clone(),
        speed_mps=zeros.clone(),
        s_m=zeros.clone(),
        accel_mps2=zeros.clone(),
        prev_action=torch.zeros(b, n, 2, dtype=dtype),
        spawn_step=torch.full((b, n), -1, dtype=torch.long),
        end_step=torch.full((b, n), -1, dtype=torch.long),
        hit_vv=torch.zeros(b, n, dtype=torch.bool),
        hit_vr=torch.zeros(b, n, dtype=torch.bool),
        hit_rr=torch.zeros(b, n, dtype=torch.bool),
        energy_pos_j=zeros.clone(),
        energy_regen_j=zeros.clone(),
        distance_m=zeros.clone(),
        jerk_sq_sum=zeros.clone(),
        jerk_count=zeros.clone(),
        min_distance_m=torch.full((b,), math.inf, dtype=dtype),
        clipped=torch.zeros(b, dtype=torch.long),
    )
