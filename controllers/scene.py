"""What the analytic safety references see of one agent's situation, in NumPy.

The CBF-QP and the NMPC solve one small problem per agent and decision, so they work on a
per-scene NumPy snapshot (``Scene``) taken once per step from the batched simulator state,
rather than on the batch itself.

Disc covers (shared by the CBF and the NMPC): a box of length L and width W is covered by
``n = ceil(L / W)`` equal discs with centres on its long axis at offsets
``-L/2 + (2k + 1) L / (2n)``, each of radius ``sqrt((L / 2n)^2 + (W / 2)^2)``, the half diagonal of
its share of the box. So a 4.7 x 1.9 m car gets 3 discs of 1.231 m and a 0.7 x 0.6 m robot one of
0.461 m. The cover is conservative: disjoint covers imply disjoint boxes.

Predictions of the other agents (the references' "given predicted trajectories"):
- constant velocity (``cv_prediction``): heading held, speed held, vehicles along their current
  course (heading plus the slip angle of the last steering command), robots along their corridor;
- replayed (``Prediction`` built from a recorded trace): the ground-truth poses that followed.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from sim.config import SimConfig
from sim.state import ScenarioBatch, SimState

ACTION_WEIGHT = np.array([1.0, 1.0])
"""Diagonal of the weight matrix W of the action deviation, in normalised units. DMPS's step is
Euclidean in normalised units, so the CBF-QP and the NMPC use W = I as well."""


def accel_map(params) -> tuple[float, float]:
    """(mid, half) of a class's acceleration bounds: a = mid + half * u for the normalised u."""
    return 0.5 * (params.accel_max_mps2 + params.accel_min_mps2), 0.5 * (params.accel_max_mps2 - params.accel_min_mps2)


@dataclass(frozen=True)
class DiscCover:
    offsets_m: np.ndarray
    """(n,) disc centres along the box's long axis from its centre, m."""
    radius_m: float


def disc_cover(half_extent_m) -> DiscCover:
    """Equal discs along the long axis that cover a box with these half extents (module doc)."""
    return _disc_cover(float(half_extent_m[0]), float(half_extent_m[1]))


@functools.lru_cache(maxsize=64)
def _disc_cover(half_l: float, half_w: float) -> DiscCover:
    n = max(1, math.ceil(half_l / half_w - 1e-9))
    share = half_l / n  # half length of each disc's share
    offsets = -half_l + share * (2 * np.arange(n) + 1)
    return DiscCover(offsets, math.hypot(share, half_w))


@dataclass(frozen=True)
class Scene:
    """One scenario at one step, as NumPy arrays over its N slots (a snapshot, never mutated)."""

    is_vehicle: np.ndarray
    """(N,) bool."""
    active: np.ndarray
    """(N,) bool, the agent acts this step."""
    pos_m: np.ndarray
    """(N, 2) box centres."""
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    s_m: np.ndarray
    """(N,) progress along the route (robots: arc length on the corridor)."""
    steer_rad: np.ndarray
    """(N,) last steering command (vehicles), rad."""
    half_extent_m: np.ndarray
    """(N, 2)."""
    entry_xy_m: np.ndarray
    route_heading_rad: np.ndarray
    route_length_m: np.ndarray
    lane_y_m: np.ndarray
    cfg: SimConfig

    @property
    def n(self) -> int:
        return len(self.is_vehicle)

    @functools.cached_property
    def velocity_mps(self) -> np.ndarray:
        """(N, 2) velocity vectors: vehicles along heading + slip angle, robots along the corridor."""
        beta = np.arctan(0.5 * np.tan(self.steer_rad))
        course = np.where(self.is_vehicle, self.heading_rad + beta, self.route_heading_rad)
        return self.speed_mps[:, None] * np.stack((np.cos(course), np.sin(course)), -1)

    @functools.cached_property
    def discs(self) -> dict[str, np.ndarray]:
        """Every agent's disc cover, stacked: ``centre`` (D, 2), ``velocity`` (D, 2) (the agent's own,
        constant-velocity), ``radius`` (D,), ``owner`` (D,) slot and ``index`` (D,) disc number."""
        cs, vs, rs, owner, kk = [], [], [], [], []
        e = np.stack((np.cos(self.heading_rad), np.sin(self.heading_rad)), -1)
        for j in range(self.n):
            cj = disc_cover(self.half_extent_m[j])
            nd = len(cj.offsets_m)
            cs.append(self.pos_m[j] + cj.offsets_m[:, None] * e[j])
            vs.append(np.broadcast_to(self.velocity_mps[j], (nd, 2)))
            rs.append(np.full(nd, cj.radius_m))
            owner.append(np.full(nd, j))
            kk.append(np.arange(nd))
        return {
            "centre": np.concatenate(cs),
            "velocity": np.concatenate(vs),
            "radius": np.concatenate(rs),
            "owner": np.concatenate(owner),
            "index": np.concatenate(kk),
        }

    def neighbours(self, i: int, range_m: float, k: int) -> np.ndarray:
        """Indices of up to ``k`` other active agents whose centres lie within ``range_m`` of agent i, nearest first."""
        d = np.hypot(*(self.pos_m - self.pos_m[i]).T)
        ok = self.active.copy()
        ok[i] = False
        ok &= d < range_m
        idx = np.nonzero(ok)[0]
        return idx[np.argsort(d[idx], kind="stable")][:k]

    def poses(self) -> np.ndarray:
        """(N, 3) x, y, heading."""
        return np.concatenate((self.pos_m, self.heading_rad[:, None]), -1)


def scene_from_state(batch: ScenarioBatch, state: SimState, b: int, cfg: SimConfig) -> Scene:
    """The snapshot of scenario ``b`` (float64 NumPy)."""

    def g(t):
        return t[b].detach().cpu().double().numpy()

    return Scene(
        is_vehicle=batch.is_vehicle.cpu().numpy().astype(bool),
        active=state.active[b].cpu().numpy().astype(bool),
        pos_m=g(state.pos_m),
        heading_rad=g(state.heading_rad),
        speed_mps=g(state.speed_mps),
        s_m=g(state.s_m),
        steer_rad=g(state.prev_action)[:, 1],
        half_extent_m=batch.half_extent_m.cpu().double().numpy(),
        entry_xy_m=g(batch.entry_xy_m),
        route_heading_rad=g(batch.route_heading_rad),
        route_length_m=g(batch.route_length_m),
        lane_y_m=g(batch.lane_y_m),
        cfg=cfg,
    )


@dataclass(frozen=True)
class Prediction:
    """Predicted poses of some agents over the horizon (the NMPC's obstacles)."""

    agents: np.ndarray
    """(M,) slot indices."""
    poses: np.ndarray
    """(H + 1, M, 3) x, y, heading at steps 0..H (step 0 is now)."""
    half_extent_m: np.ndarray
    """(M, 2)."""
    source: str
    """``constant_velocity`` or ``replay``."""


def cv_prediction(scene: Scene, agents: np.ndarray, horizon: int) -> Prediction:
    """Constant-velocity poses of ``agents`` over ``horizon`` steps (module doc)."""
    agents = np.asarray(agents, dtype=int)
    dt = scene.cfg.dt_s
    vel = scene.velocity_mps[agents]  # (M, 2)
    k = np.arange(horizon + 1)[:, None, None] * dt
    xy = scene.pos_m[agents][None] + k * vel[None]
    hd = np.broadcast_to(scene.heading_rad[agents][None, :, None], (horizon + 1, len(agents), 1))
    return Prediction(agents, np.concatenate((xy, hd), -1), scene.half_extent_m[agents], "constant_velocity")


def replay_prediction(poses: np.ndarray, on_map: np.ndarray, t: int, agents, horizon: int, half) -> Prediction:
    """Ground-truth poses from a recorded trace (``Trace.poses``/``on_map``), steps t..t+H.

    An agent that leaves the map (finishes) is moved far away from then on; past the end of the
    trace the last pose is held.
    """
    agents = np.asarray(agents, dtype=int)
    idx = np.minimum(np.arange(t, t + horizon + 1), len(poses) - 1)
    out = poses[idx][:, agents].copy()
    gone = ~on_map[idx][:, agents]
    out[gone, 0] = 1e4
    out[gone, 1] = 1e4
    return Prediction(agents, out, np.asarray(half)[agents], "replay")


def scene_from_agents(agents: list[dict], cfg: SimConfig) -> Scene:
    """A hand-made Scene from per-agent dicts with ``kind`` (vehicle or robot), ``x``, ``y``,
    ``heading``, ``speed`` and optionally ``steer`` (vehicles) and ``s`` (robots: arc length
    already travelled; the corridor then starts ``s`` behind the pose). For tests and examples."""
    n = len(agents)
    veh = np.array([a["kind"] == "vehicle" for a in agents])
    pos = np.array([[a["x"], a["y"]] for a in agents], float)
    hd = np.array([a["heading"] for a in agents], float)
    s = np.array([a.get("s", 0.0) for a in agents], float)
    unit = np.stack((np.cos(hd), np.sin(hd)), -1)
    v, r = cfg.vehicle, cfg.robot
    half = [(v.length_m / 2, v.width_m / 2) if k else (r.length_m / 2, r.width_m / 2) for k in veh]
    return Scene(
        is_vehicle=veh,
        active=np.ones(n, bool),
        pos_m=pos,
        heading_rad=hd,
        speed_mps=np.array([a["speed"] for a in agents], float),
        s_m=s,
        steer_rad=np.array([a.get("steer", 0.0) for a in agents], float),
        half_extent_m=np.array(half, float),
        entry_xy_m=pos - s[:, None] * unit,
        route_heading_rad=hd.copy(),
        route_length_m=np.full(n, 100.0),
        lane_y_m=pos[:, 1].copy(),
        cfg=cfg,
    )
