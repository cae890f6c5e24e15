"""Episodes of a campaign: simulated in batches, recorded in full, scored for the search.

Per episode it keeps the trace (poses and status codes at every step, as simulated) and three
robustness figures over the pairs of agents that acted in a step, at the poses the step produced
(collision poses included, spawn poses only once the agent has moved: the rule of the simulator's
own ``min_distance_m``, so ``robustness_m`` is DESIGN.md section 5's robustness, one definition):
- ``robustness_m``: the minimum signed distance between footprints, m;
- ``vr_robustness_m``: the same over vehicle-robot pairs only, m;
- ``weighted``: the minimum of d_ij / d_safe,ij, with the safe distances of ``sim.reward``'s pair
  weights (3 m for a vehicle and a robot, 2 m otherwise), so a vehicle-robot gap counts as two
  thirds of the same gap between two agents of one class. This is the search's objective
  (minimised); it is negative exactly when two footprints overlap.

A trace depends on the batch it ran in only through floating-point paths of the policy's matrix
products (about 1e-6 m between a batch of 1 and one of 64), so each record carries its batch
size and row, and a replay runs the same layout (``replay_layout``).
"""

from __future__ import annotations

import contextlib
import hashlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch

from sim.config import SimConfig
from sim.env import IntersectionEnv
from sim.reward import pair_weights
from sim.scenario import Scenario
from sim.state import COLLIDED, ScenarioBatch, SimState, on_map_of

Controller = Callable[[ScenarioBatch, SimState, torch.Tensor], torch.Tensor]
"""Maps (batch, state, observations (B, N, O)) to actions (B, N, 2) in physical units."""


@dataclass(frozen=True)
class EpisodeRecord:
    """One simulated episode of a campaign."""

    poses: np.ndarray
    """(T, N, 3) x, y, heading of every slot at every step, as simulated (float32 by default)."""
    status: np.ndarray
    """(T, N) status codes (``sim.state``)."""
    is_vehicle: np.ndarray
    """(N,) slot classes (vehicles first)."""
    half: np.ndarray
    """(N, 2) half extents, m."""
    slot_agent: np.ndarray
    """(N,) index in the scenario's ``agents`` of each slot, -1 for an unused one."""
    robustness_m: float
    vr_robustness_m: float
    weighted: float
    collided: bool
    """The simulator ended at least one agent in a collision."""
    vr_collided: bool
    """... in a vehicle-robot collision."""
    batch_size: int
    row: int

    @property
    def on_map(self) -> np.ndarray:
        return on_map_of(self.status)

    def trace_sha256(self) -> str:
        """Digest of the poses and status codes, bit for bit: equal digests mean identical traces."""
        return trace_digest(self.poses, self.status)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Runs the block at ``n`` torch threads, the partition of the matrix products a recorded trace depends on,
    and restores the caller's count after."""
    own = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(own)


def trace_digest(poses: np.ndarray, status: np.ndarray) -> str:
    """SHA-256 of a trace's poses (T, N, 3) and status codes (T, N), bit for bit."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(poses).tobytes())
    h.update(np.ascontiguousarray(status).tobytes())
    return h.hexdigest()


def slot_agents(scen: Scenario, n_vehicles: int, n_robots: int) -> np.ndarray:
    """(N,) scenario agent index of each slot, as ``sim.state.build_batch`` lays agents out."""
    out = np.full(n_vehicles + n_robots, -1, dtype=np.int64)
    v = [k for k, a in enumerate(scen.agents) if a.kind == "vehicle"]
    r = [k for k, a in enumerate(scen.agents) if a.kind == "robot"]
    out[: len(v)] = v
    out[n_vehicles : n_vehicles + len(r)] = r
    return out


def _pair_minima(info, vr: torch.Tensor, d_safe: torch.Tensor) -> torch.Tensor:
    """(B, 3) this step's (plain, vehicle-robot, weighted) minimum over the pairs that both acted, from the
    distances the simulator's step took its events from (+inf where no such pair); ``vr``: (N, N) the
    vehicle-robot pairs."""
    sd = info.pair_distance_m
    both = info.acted[:, :, None] & info.acted[:, None, :]
    vr_min = torch.where(both & vr, sd, math.inf).flatten(1).amin(-1)
    weighted = torch.where(both, sd / d_safe, math.inf).flatten(1).amin(-1)
    return torch.stack((info.min_pair_distance_m, vr_min, weighted), -1)


def rollout(
    scenarios: list[Scenario],
    controller: Controller,
    cfg: SimConfig,
    n_vehicles: int,
    n_robots: int,
    dtype: torch.dtype = torch.float32,
) -> list[EpisodeRecord]:
    """Simulates the scenarios as one batch to the end; returns one record per scenario."""
    env = IntersectionEnv(cfg, n_vehicles, n_robots, dtype=dtype)
    obs = env.reset(scenarios)
    poses, status = [], []

    def snap():
        st = env.state
        poses.append(torch.cat((st.pos_m, st.heading_rad[..., None]), -1).clone())
        status.append(st.status.clone())

    snap()
    ends = [env.done().clone()]
    _, d_safe = pair_weights(env.is_vehicle, cfg.reward, dtype)
    vr = env.is_vehicle[:, None] != env.is_vehicle[None, :]
    minima = torch.full((len(scenarios), 3), math.inf, dtype=dtype)  # robustness over the pairs that acted
    with torch.no_grad():
        while not bool(ends[-1].all()):
            res = env.step(controller(env.batch, env.state, obs))
            obs = res.obs
            minima = torch.minimum(minima, _pair_minima(res.info, vr, d_safe))
            snap()
            ends.append(env.done().clone())
    p = torch.stack(poses, 1)  # (B, T, N, 3)
    s = torch.stack(status, 1)  # (B, T, N)
    # Each episode's trace stops at its own end, so it does not depend on the rest of the batch.
    length = torch.stack(ends, 1).to(torch.int8).argmax(1) + 1  # (B,) first done pose, inclusive
    half = env.batch.half_extent_m
    iv = env.is_vehicle
    records = []
    for k, scen in enumerate(scenarios):
        pk, sk = p[k, : int(length[k])], s[k, : int(length[k])].numpy()
        plain, vr, weighted = (float(m) for m in minima[k])
        records.append(
            EpisodeRecord(
                poses=pk.numpy(),
                status=sk,
                is_vehicle=iv.numpy(),
                half=half.numpy(),
                slot_agent=slot_agents(scen, n_vehicles, n_robots),
                robustness_m=plain,
                vr_robustness_m=vr,
                weighted=weighted,
                collided=bool((env.state.status[k] == COLLIDED).any()),
                vr_collided=bool(env.state.hit_vr[k].any()),
                batch_size=len(scenarios),
                row=k,
            )
        )
    return records


def replay_layout(
    scen: Scenario, controller: Controller, cfg: SimConfig, n_vehicles: int, n_robots: int, batch_size: int, row: int
) -> EpisodeRecord:
    """Re-simulates one scenario at the batch size and row it first ran at (``layout_batch``), which reproduces
    its trace bit for bit on the same machine and thread count."""
    return rollout(layout_batch(scen, batch_size, row), controller, cfg, n_vehicles, n_robots)[row]


def layout_batch(scen: Scenario, batch_size: int, row: int) -> list[Scenario]:
    """The batch a replay of a scenario found at ``row`` of a batch of ``batch_size`` runs: every row a copy of
    it."""
    if not 0 <= row < batch_size:
        raise ValueError(f"row {row} is outside a batch of {batch_size}")
    return [scen] * batch_size
