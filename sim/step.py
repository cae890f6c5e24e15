"""The pure simulator step: ``step(batch, state, action) -> (state, StepInfo)``.

Order within one step of dt:
1. Actions are checked (NaN raises), clipped to their bounds, and the clipped components counted.
2. Active agents move (``sim.dynamics``); the others stay where they are.
3. Footprints are compared pairwise (exact signed distance). Overlapping active agents collide
   and end; vehicles with a corner beyond a road edge end off-road; agents that reach the end of
   their route finish.
4. The reward terms are computed (``sim.reward``).
5. Time advances, and agents due to spawn enter if their entry is clear: no footprint of an agent
   that was active in this step within the newcomer's full-braking stopping distance (plus 0.5 m)
   ahead of its entry box. An agent that ended in this step still stands at its last pose at this
   instant, so it blocks the entry too. Otherwise they wait, and the wait counts as delay.
A scenario whose episode is over (time limit, or nobody left) no longer changes.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

from sim.config import SimConfig
from sim.dynamics import path_pose, path_step, vehicle_step
from sim.geometry import box_corners, boxes_overlap, lateral_offset, pairwise_signed_distance
from sim.map import LANE_WIDTH_M, ROAD_EDGE_Y_M
from sim.reward import pair_weights, reward_terms
from sim.safety import closing_weights, cost_from_distances
from sim.spaces import normalize_action, slot_action_bounds, slot_speed_max
from sim.state import ACTIVE, COLLIDED, FINISHED, OFFROAD, WAITING, ScenarioBatch, SimState

SPAWN_EPS_S = 1e-6
SPAWN_MARGIN_M = 0.5


@dataclass(frozen=True)
class StepInfo:
    """What one step produced besides the new state."""

    reward: dict[str, torch.Tensor]
    """Reward terms, each (B, N)."""
    acted: torch.Tensor
    """(B, N) agents that were active during the step."""
    min_pair_distance_m: torch.Tensor
    """(B,) smallest signed distance between active footprints after the step (+inf if < 2)."""
    done: torch.Tensor
    """(B,) the episode is over."""
    clipped: torch.Tensor
    """(B,) action components clipped this step."""
    safety_cost: torch.Tensor
    """(B, N) ground-truth separation cost after the step (``sim.safety``), 0 for agents that
    did not act."""
    pair_distance_m: torch.Tensor
    """(B, N, N) signed distance between every two footprints after the step, the one the events and
    ``min_pair_distance_m`` were taken from; only pairs that both acted mean anything."""

    @property
    def total_reward(self) -> torch.Tensor:
        return sum(self.reward.values())


class Stepper:
    """Holds the per-layout constants of a batch and applies the pure step.

    Args:
        cfg: simulator configuration.
        is_vehicle: (N,) slot classes.
        dtype: float dtype of the state.
        pairwise_fn: optional replacement of ``pairwise_signed_distance`` (e.g. compiled).
    """

    def __init__(self, cfg: SimConfig, is_vehicle: torch.Tensor, dtype=torch.float32, pairwise_fn=None):
        self.cfg = cfg
        self.is_vehicle = is_vehicle
        self.low, self.high = slot_action_bounds(cfg, is_vehicle, dtype)
        self.weights, self.safe_m = pair_weights(is_vehicle, cfg.reward, dtype)
        vi, vj = is_vehicle[:, None], is_vehicle[None, :]
        self.pair_vv, self.pair_rr = vi & vj, ~vi & ~vj
        self.pair_vr = ~self.pair_vv & ~self.pair_rr
        self.pairwise = pairwise_fn or pairwise_signed_distance
        self.n_vehicles = int(is_vehicle.sum())
        self.v_ref = 0.5 * slot_speed_max(cfg, is_vehicle, dtype)

    def _safety_cost(self, sd, both, pos, heading, speed) -> torch.Tensor:
        """(B, N) the ground-truth safety cost of ``sim.safety`` after the step (``cfg.safety_cost``)."""
        if self.cfg.safety_cost == "separation":
            return cost_from_distances(sd, both, self.weights, self.safe_m)
        vel = speed[..., None] * torch.stack((torch.cos(heading), torch.sin(heading)), -1)
        kappa = closing_weights(pos, vel, self.v_ref)
        return cost_from_distances(sd, both, self.weights * kappa, self.safe_m)

    def done(self, state: SimState) -> torch.Tensor:
        """(B,) the episode is over: time limit reached, or no agent waiting or active."""
        alive = ((state.status == WAITING) | (state.status == ACTIVE)).any(-1)
        return (state.step >= self.cfg.max_steps) | ~alive

    def spawn(
        self, batch: ScenarioBatch, state: SimState, running: torch.Tensor, present: torch.Tensor | None = None
    ) -> SimState:
        """Enters the agents that are due, when their entry is clear.

        Args:
            present: (B, N) the agents whose footprints stand in the world at this instant and so can
                block an entry; the active ones when omitted. The step passes the agents that acted in
                it: one that finished, collided or left the road in it is still at its last pose now."""
        t_s = state.step.to(batch.spawn_t_s.dtype) * self.cfg.dt_s
        due = (state.status == WAITING) & (batch.spawn_t_s <= t_s[:, None] + SPAWN_EPS_S) & running[:, None]
        if not bool(due.any()):
            return state
        half = batch.half_extent_m
        entry, ehd = batch.entry_xy_m, batch.route_heading_rad
        # The entry must be clear of active agents over the newcomer's stopping distance at
        # full braking from its initial speed, plus a margin: its box stretched forward.
        brake = torch.where(self.is_vehicle, -self.cfg.vehicle.accel_min_mps2, -self.cfg.robot.accel_min_mps2)
        reach = batch.init_speed_mps.square() / (2.0 * brake) + SPAWN_MARGIN_M  # (B, N)
        zone_c = entry + 0.5 * reach[..., None] * batch.route_unit
        zone_h = torch.stack((half[:, 0].expand_as(reach) + 0.5 * reach, half[:, 1].expand_as(reach)), -1)
        # (B, N, N): entry zone of i against the current box of j; entry box of i against that of j.
        vs_now = boxes_overlap(
            zone_c[:, :, None],
            ehd[:, :, None],
            zone_h[:, :, None],
            state.pos_m[:, None],
            state.heading_rad[:, None],
            half[None, None],
        )
        vs_entry = boxes_overlap(
            entry[:, :, None], ehd[:, :, None], half[None, :, None], entry[:, None], ehd[:, None], half[None, None]
        )
        n = due.shape[1]
        lower = torch.tril(torch.ones(n, n, dtype=torch.bool), diagonal=-1)
        present = state.active if present is None else present
        blocked = (vs_now & present[:, None, :]).any(-1) | (vs_entry & due[:, None, :] & lower).any(-1)
        enter = due & ~blocked
        e2 = enter[..., None]
        return dataclasses.replace(
            state,
            status=torch.where(enter, ACTIVE, state.status).to(torch.int8),
            pos_m=torch.where(e2, entry, state.pos_m),
            heading_rad=torch.where(enter, ehd, state.heading_rad),
            speed_mps=torch.where(enter, batch.init_speed_mps, state.speed_mps),
            s_m=torch.where(enter, 0.0, state.s_m),
            accel_mps2=torch.where(enter, 0.0, state.accel_mps2),
            prev_action=torch.where(e2, 0.0, state.prev_action),
            spawn_step=torch.where(enter, state.step[:, None], state.spawn_step),
        )

    def step(self, batch: ScenarioBatch, state: SimState, action: torch.Tensor) -> tuple[SimState, StepInfo]:
        """Advances every scenario by one dt. ``action`` is (B, N, 2) in physical units."""
        cfg, dt = self.cfg, self.cfg.dt_s
        if torch.isnan(action).any():
            bad = torch.nonzero(torch.isnan(action).any(-1))[0].tolist()
            raise ValueError(f"NaN action for scenario {bad[0]}, slot {bad[1]}")
        action = action.to(state.speed_mps.dtype)
        running = ~self.done(state)
        acted = state.active & running[:, None]
        cmd = torch.minimum(torch.maximum(action, self.low), self.high)
        # Robots' unused second component is not counted as clipped.
        n_clipped = ((cmd != action) & (self.high > self.low) & acted[..., None]).sum((-1, -2))

        iv = self.is_vehicle
        v, r = cfg.vehicle, cfg.robot
        # 2. dynamics
        pos_v, hd_v, sp_v = vehicle_step(
            state.pos_m,
            state.heading_rad,
            state.speed_mps,
            cmd[..., 0],
            cmd[..., 1],
            v.wheelbase_m,
            v.speed_max_mps,
            dt,
        )
        s_r, sp_r = path_step(state.s_m, state.speed_mps, cmd[..., 0], r.speed_max_mps, dt)
        s_r = torch.minimum(s_r, batch.route_length_m)
        pos_r = path_pose(batch.entry_xy_m, batch.route_heading_rad, s_r)
        pos = torch.where(iv[:, None], pos_v, pos_r)
        heading = torch.where(iv, hd_v, batch.route_heading_rad)
        speed = torch.where(iv, sp_v, sp_r)
        s_v = ((pos - batch.entry_xy_m) * batch.route_unit).sum(-1)
        s_new = torch.where(iv, s_v, s_r)
        a2 = acted[..., None]
        pos = torch.where(a2, pos, state.pos_m)
        heading = torch.where(acted, heading, state.heading_rad)
        speed_new = torch.where(acted, speed, state.speed_mps)
        s_new = torch.where(acted, s_new, state.s_m)
        accel = torch.where(acted, (speed_new - state.speed_mps) / dt, state.accel_mps2)

        # 3. events
        sd = self.pairwise(pos, heading, batch.half_extent_m)  # (B, N, N)
        both = acted[:, :, None] & acted[:, None, :]
        hit = (sd < 0.0) & both
        collided = hit.any(-1)
        hit_vv = (hit & self.pair_vv).any(-1)
        hit_vr = (hit & self.pair_vr).any(-1)
        hit_rr = (hit & self.pair_rr).any(-1)
        min_sd = torch.where(both, sd, math.inf).flatten(1).amin(-1)
        nv = self.n_vehicles
        corners_y = box_corners(pos[:, :nv], heading[:, :nv], batch.half_extent_m[:nv])[..., 1]
        off_v = (corners_y.abs() > ROAD_EDGE_Y_M).any(-1)
        offroad = torch.zeros_like(acted)
        offroad[:, :nv] = off_v
        offroad = offroad & acted & ~collided
        finished = acted & ~collided & ~offroad & (s_new >= batch.route_length_m)
        ended = collided | offroad | finished  # each within ``acted``

        # 4. rewards (vehicles' routes are straight: the lane's centre line is the route line)
        off_before = lateral_offset(state.pos_m, batch.entry_xy_m, batch.route_unit)
        off_after = lateral_offset(pos, batch.entry_xy_m, batch.route_unit)
        terms = reward_terms(
            cfg.reward,
            acted,
            normalize_action(cmd, self.low, self.high),
            normalize_action(state.prev_action, self.low, self.high),
            sd,
            both,
            self.weights,
            self.safe_m,
            finished,
            collided,
            offroad,
            (s_new - state.s_m) / batch.route_length_m,
            torch.where(iv, (off_before.abs() - off_after.abs()) / LANE_WIDTH_M, 0.0),
            acted & ~ended & (state.step[:, None] + 1 >= cfg.max_steps),
        )

        # Episode statistics (vehicles: energy and jerk).
        ec = cfg.energy
        v_mid = 0.5 * (state.speed_mps + speed_new)
        force = ec.mass_kg * accel + ec.mass_kg * ec.gravity_mps2 * ec.rolling_resistance * (v_mid > 0)
        force = force + 0.5 * ec.air_density_kgpm3 * ec.drag_area_m2 * v_mid.square()
        power = force * v_mid
        veh_acted = acted & iv
        e_pos = torch.where(veh_acted, power.clamp_min(0.0) * dt / ec.drivetrain_efficiency, 0.0)
        e_reg = torch.where(veh_acted, (-power).clamp_min(0.0) * dt * ec.regen_efficiency, 0.0)
        had_prev = acted & (state.step[:, None] > state.spawn_step)
        jerk = (accel - state.accel_mps2) / dt
        jerk_ok = veh_acted & had_prev

        step_next = state.step + running.long()
        status = state.status
        status = torch.where(finished, FINISHED, status)
        status = torch.where(offroad, OFFROAD, status)
        status = torch.where(collided, COLLIDED, status).to(torch.int8)
        new = dataclasses.replace(
            state,
            step=step_next,
            status=status,
            pos_m=pos,
            heading_rad=heading,
            speed_mps=speed_new,
            s_m=s_new,
            accel_mps2=accel,
            prev_action=torch.where(a2, cmd, state.prev_action),
            end_step=torch.where(ended, step_next[:, None], state.end_step),
            hit_vv=state.hit_vv | hit_vv,
            hit_vr=state.hit_vr | hit_vr,
            hit_rr=state.hit_rr | hit_rr,
            energy_pos_j=state.energy_pos_j + e_pos,
            energy_regen_j=state.energy_regen_j + e_reg,
            distance_m=state.distance_m + torch.where(acted, v_mid * dt, 0.0),
            jerk_sq_sum=state.jerk_sq_sum + torch.where(jerk_ok, jerk.square(), 0.0),
            jerk_count=state.jerk_count + jerk_ok.to(accel.dtype),
            min_distance_m=torch.minimum(state.min_distance_m, min_sd),
            clipped=state.clipped + n_clipped,
        )
        # 5. spawn for the next step
        new = self.spawn(batch, new, running, present=acted)
        info = StepInfo(
            reward=terms,
            acted=acted,
            min_pair_distance_m=min_sd,
            done=self.done(new),
            clipped=n_clipped,
            safety_cost=self._safety_cost(sd, both, pos, heading, speed_new),
            pair_distance_m=sd,
        )
        return new, info
