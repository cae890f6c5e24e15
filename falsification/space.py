"""The search space of a falsification campaign: the spawn times of a base scenario's agents.

A point is a vector ``u`` in the unit cube [0, 1]^D, one coordinate per agent (n agents of the
base scenario, in its order); coordinate k maps to the spawn time ``u_k * t_max``. Routes and
directions stay those of the base scenario, and its initial speeds too, unless the optional
dimensions of DESIGN.md section 9 are switched on: ``search_speeds`` adds one coordinate per agent
for its initial speed, and ``search_routes`` one for its route (a vehicle's lane, which fixes its
direction; a robot's corridor and direction). Their blocks follow the spawn times in that order, so
D is n, 2n or 3n.

A corridor is a 1D path that two robots travelling it in opposite directions can never pass, so
the scenario format gives each corridor one direction. The route map repairs that in agent order:
a robot drawn onto a corridor that an earlier robot travels the other way takes that robot's
direction.

Spawn times drawn independently often put two agents of the same entry too close: the scenario
format rejects an agent that would spawn inside an earlier one still at its entry (93% of uniform
draws over a dense scenario). So the map from ``u`` to a scenario repairs that one way, in spawn
order: an agent whose entry (route and direction) was taken by an earlier agent at time t_i waits
for the headway that agent needs to clear it at its initial speed,

    t_j >= t_i + (L + margin) / v_i,

and a repaired time past ``t_max`` makes the point invalid. The repaired scenario is validated
in full, so any remaining conflict (between different entries) also makes the point invalid.
The repair is deterministic, so a point always names the same episode.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from sim.config import RobotParams, VehicleParams
from sim.map import IntersectionMap, arterial_map
from sim.scenario import SPAWN_T_MAX_S, Scenario, ScenarioError

HEADWAY_MARGIN_M = 0.1
"""Clear gap added to the bumper-to-bumper headway of two agents of one entry, m."""


@dataclass(frozen=True)
class SpawnSpace:
    """Spawn times of ``base``'s agents, bounded to [0, ``t_max_s``], and optionally their initial speeds."""

    base: Scenario
    t_max_s: float = SPAWN_T_MAX_S
    """Latest spawn time, s (the scenario format's bound)."""
    search_speeds: bool = False
    """Also search each agent's initial speed: coordinate D + k maps to (0.5 + 0.5 u) of its class's top
    speed, rounded to 1 mm/s (the generator's range); otherwise the base scenario's speeds stay."""
    search_routes: bool = False
    """Also search each agent's route: a vehicle's coordinate picks one of the map's lanes (its direction
    is the lane's), a robot's one of the corridors times the two directions (repaired as the module doc says)."""
    vehicle: VehicleParams = dataclasses.field(default_factory=VehicleParams)
    robot: RobotParams = dataclasses.field(default_factory=RobotParams)
    world: IntersectionMap = dataclasses.field(default_factory=arterial_map)

    def __post_init__(self):
        if not 0.0 < self.t_max_s <= SPAWN_T_MAX_S:
            raise ValueError(f"SpawnSpace.t_max_s must be in (0, {SPAWN_T_MAX_S:g}], got {self.t_max_s}")

    @property
    def dim(self) -> int:
        return len(self.base.agents) * (1 + int(self.search_speeds) + int(self.search_routes))

    def _check(self, u) -> np.ndarray:
        u = np.asarray(u, dtype=np.float64)
        if u.shape != (self.dim,):
            raise ValueError(f"a point of this space has shape ({self.dim},), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("a point must be finite")
        return np.clip(u, 0.0, 1.0)

    def speeds_mps(self, u: np.ndarray) -> np.ndarray:
        """(n,) initial speeds the point gives the agents, m/s."""
        u = self._check(u)
        agents = self.base.agents
        if not self.search_speeds:
            return np.array([a.speed_mps for a in agents], dtype=np.float64)
        top = np.array(
            [self.vehicle.speed_max_mps if a.kind == "vehicle" else self.robot.speed_max_mps for a in agents]
        )
        return np.round((0.5 + 0.5 * u[len(agents) : 2 * len(agents)]) * top, 3)

    def routes(self, u: np.ndarray) -> list[tuple[int, int]]:
        """(route, direction) of every agent: the base scenario's, or the point's route coordinates."""
        u = self._check(u)
        agents = self.base.agents
        if not self.search_routes:
            return [(a.route, a.direction) for a in agents]
        n = len(agents)
        lanes, corridors = self.world.lanes, self.world.corridors
        taken: dict[int, int] = {}  # corridor -> the direction its first robot travels it
        out = []
        for a, x in zip(agents, u[(self.dim - n) :], strict=True):
            if a.kind == "vehicle":
                lane = min(int(x * len(lanes)), len(lanes) - 1)
                out.append((lane, lanes[lane].direction))
                continue
            pick = min(int(x * 2 * len(corridors)), 2 * len(corridors) - 1)
            corridor = pick // 2
            direction = taken.setdefault(corridor, 1 if pick % 2 == 0 else -1)
            out.append((corridor, direction))
        return out

    def spawn_times(self, u: np.ndarray) -> np.ndarray | None:
        """(n,) repaired spawn times, s, rounded to 1 ms; None when the repair runs past ``t_max_s``."""
        u = self._check(u)
        n = len(self.base.agents)
        speed = self.speeds_mps(u)
        routes = self.routes(u)
        t = np.round(u[:n] * self.t_max_s, 3)
        free_at: dict[tuple[str, int, int], float] = {}  # entry -> earliest time the next agent may enter
        for k in sorted(range(n), key=lambda k: (t[k], k)):
            a = self.base.agents[k]
            entry = (a.kind, *routes[k])
            if entry in free_at and t[k] < free_at[entry]:
                t[k] = math.ceil(free_at[entry] * 1000.0) / 1000.0
            if t[k] > self.t_max_s:
                return None
            free_at[entry] = t[k] + self._headway_s(a.kind, speed[k])
        return t

    def _headway_s(self, kind: str, speed_mps: float) -> float:
        """Time an agent needs at its initial speed to clear its entry for a follower of its class
        (one entry serves one class, so leader and follower have the same length L)."""
        length = self.vehicle.length_m if kind == "vehicle" else self.robot.length_m
        return (length + HEADWAY_MARGIN_M) / speed_mps if speed_mps > 0.0 else math.inf

    def scenario(self, u: np.ndarray) -> Scenario | None:
        """The valid scenario a point names, or None when it has none."""
        t = self.spawn_times(u)
        if t is None:
            return None
        v = self.speeds_mps(u)
        agents = tuple(
            dataclasses.replace(a, spawn_t_s=float(tk), speed_mps=float(vk), route=r, direction=d)
            for a, tk, vk, (r, d) in zip(self.base.agents, t, v, self.routes(u), strict=True)
        )
        scen = Scenario(agents, density=self.base.density, seed=self.base.seed)
        try:
            return scen.validate(self.world, self.vehicle, self.robot)
        except ScenarioError:
            return None
