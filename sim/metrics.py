"""Episode metrics of DESIGN.md section 5, with counts and 95% intervals.

- Collision rate: agents involved in at least one collision / agents spawned, split by pair
  type; also the share of episodes with any collision.
- Success rate: agents that reached their goal within the limit, without collision and without
  leaving the road / agents spawned.
- Average delay: (finish time - scheduled spawn time) - free-flow time, over finished agents
  (a spawn deferred because the entry was blocked counts as delay).
- Energy: net battery energy of vehicles (traction drawn / drivetrain efficiency, minus
  recovered braking energy, plus the kinetic energy at entry less that at the end over the
  drivetrain efficiency), per distance driven, in kWh/100 km; and the RMS of longitudinal jerk.
- Robustness: the minimum signed distance between active footprints over an episode.

Rates use the Wilson score interval.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from sim.config import EnergyConfig
from sim.state import COLLIDED, EMPTY, FINISHED, OFFROAD, WAITING, ScenarioBatch, SimState

Z95 = 1.959963984540054


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k / n; (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


def rate(k: int, n: int) -> dict:
    """A rate as ``{"value": percent, "count": k, "of": n, "ci95": [lo, hi]}`` (percent)."""
    lo, hi = wilson_interval(k, n)
    return {
        "value": 100.0 * k / n if n else float("nan"),
        "count": int(k),
        "of": int(n),
        "ci95": [100.0 * lo, 100.0 * hi],
    }


@dataclass(frozen=True)
class AgentOutcomes:
    """Flat per-agent arrays over all evaluated episodes (numpy)."""

    episode: np.ndarray
    is_vehicle: np.ndarray
    spawned: np.ndarray
    finished: np.ndarray
    collided: np.ndarray
    hit_vv: np.ndarray
    hit_vr: np.ndarray
    hit_rr: np.ndarray
    offroad: np.ndarray
    delay_s: np.ndarray
    energy_net_j: np.ndarray
    distance_m: np.ndarray
    jerk_sq_sum: np.ndarray
    jerk_count: np.ndarray
    robustness_m: np.ndarray
    """Per episode, not per agent."""


def net_energy_j(batch: ScenarioBatch, state: SimState, energy: EnergyConfig | None = None) -> torch.Tensor:
    """(B, N) net battery energy, J: traction drawn - braking recovered + (KE_entry - KE_end) / eta.

    A vehicle enters at its initial speed and ends (or is cut off by the limit) at some speed;
    the kinetic-energy term books the difference at the drivetrain efficiency, so braking from
    the entry speed cannot show as energy gained and a vehicle leaving at speed is not charged
    for the speed it keeps.
    """
    e = energy or EnergyConfig()
    ke_in = 0.5 * e.mass_kg * batch.init_speed_mps.to(torch.float64).square()
    ke_end = 0.5 * e.mass_kg * state.speed_mps.to(torch.float64).square()
    entered = state.spawn_step >= 0
    ke_term = torch.where(entered & batch.is_vehicle, (ke_in - ke_end) / e.drivetrain_efficiency, 0.0)
    return (state.energy_pos_j - state.energy_regen_j).to(torch.float64) + ke_term


def outcomes(
    batch: ScenarioBatch, state: SimState, dt_s: float, episode_offset: int = 0, energy: EnergyConfig | None = None
) -> AgentOutcomes:
    """Per-agent outcomes of finished (or time-limited) episodes."""
    status = state.status
    present = status != EMPTY
    spawned = present & (status != WAITING)
    b, n = status.shape
    t_end = state.end_step.to(torch.float64) * dt_s
    delay = t_end - batch.spawn_t_s.to(torch.float64) - batch.free_flow_s.to(torch.float64)
    ep = torch.arange(b)[:, None].expand(b, n) + episode_offset
    iv = batch.is_vehicle.expand(b, n)
    m = present  # every agent of the scenario; those that never entered have spawned = False

    def pick(x):
        return x[m].detach().cpu().numpy()

    return AgentOutcomes(
        episode=pick(ep),
        is_vehicle=pick(iv),
        spawned=pick(spawned),
        finished=pick(status == FINISHED),
        collided=pick(status == COLLIDED),
        hit_vv=pick(state.hit_vv),
        hit_vr=pick(state.hit_vr),
        hit_rr=pick(state.hit_rr),
        offroad=pick(status == OFFROAD),
        delay_s=pick(delay),
        energy_net_j=pick(net_energy_j(batch, state, energy)),
        distance_m=pick(state.distance_m.to(torch.float64)),
        jerk_sq_sum=pick(state.jerk_sq_sum.to(torch.float64)),
        jerk_count=pick(state.jerk_count.to(torch.float64)),
        robustness_m=state.min_distance_m.detach().cpu().to(torch.float64).numpy(),
    )


def merge(parts: list[AgentOutcomes]) -> AgentOutcomes:
    return AgentOutcomes(
        **{k: np.concatenate([getattr(p, k) for p in parts]) for k in AgentOutcomes.__dataclass_fields__}
    )


def summarize(o: AgentOutcomes, n_episodes: int) -> dict:
    """The metrics dict written to ``metrics.json``.

    Collision rates count agents spawned; the success rate counts every agent of the scenarios,
    so an agent whose entry stayed blocked until the time limit is a failure, not left out.
    """
    spawned = o.spawned.astype(bool)
    n = int(spawned.sum())
    n_all = len(spawned)
    finished = o.finished.astype(bool)
    veh = o.is_vehicle.astype(bool) & spawned
    delays = o.delay_s[finished]
    dist_v = o.distance_m[veh].sum()
    energy_v = o.energy_net_j[veh].sum()
    jerk_n = o.jerk_count[veh].sum()
    robust = o.robustness_m[np.isfinite(o.robustness_m)]
    collided_eps = np.unique(o.episode[o.collided.astype(bool)])
    return {
        "collision_rate": rate(int(o.collided.sum()), n),
        "vr_collision_rate": rate(int(o.hit_vr.sum()), n),
        "vv_collision_rate": rate(int(o.hit_vv.sum()), n),
        "rr_collision_rate": rate(int(o.hit_rr.sum()), n),
        "episode_collision_rate": rate(len(collided_eps), n_episodes),
        "success_rate": rate(int(finished.sum()), n_all),
        "never_spawned_rate": rate(n_all - n, n_all),
        "offroad_rate": rate(int(o.offroad.sum()), n),
        "avg_delay_s": {"value": float(delays.mean()) if len(delays) else float("nan"), "of": int(len(delays))},
        "energy_kwh_per_100km": {
            "value": float(energy_v / 3.6e6 / (dist_v / 1e5)) if dist_v > 0 else float("nan"),
            "of": int(veh.sum()),
        },
        "jerk_rms_mps3": {
            "value": float(math.sqrt(o.jerk_sq_sum[veh].sum() / jerk_n)) if jerk_n > 0 else float("nan"),
            "of": int(veh.sum()),
        },
        "robustness_min_m": {"value": float(robust.min()) if len(robust) else float("nan"), "of": int(len(robust))},
        "robustness_median_m": {
            "value": float(np.median(robust)) if len(robust) else float("nan"),
            "of": int(len(robust)),
        },
        "episodes": n_episodes,
        "agents_spawned": n,
        "agents_total": n_all,
    }
