"""Scenarios: validated, JSON round-tripping descriptions of one episode's traffic.

A scenario lists agents, each with a class, a spawn time, an entry lane (vehicles) or corridor
(robots), a direction of travel and an initial speed. Generators draw light, medium and dense
scenarios from a seed, so the same seed always gives the same scenario.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from sim.config import RobotParams, VehicleParams
from sim.geometry import boxes_overlap
from sim.map import IntersectionMap, arterial_map

SPAWN_T_MAX_S = 10.0
DENSITIES = {"light": (3, 4), "medium": (6, 9), "dense": (10, 15)}
"""Density name -> (vehicles, robots), DESIGN.md section 3."""
FORMAT = "dmps-verify/scenario"
VERSION = 1


class ScenarioError(ValueError):
    """A scenario that fails validation; ``field`` names the offending entry."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


@dataclass(frozen=True)
class AgentSpec:
    """One agent of a scenario."""

    kind: str
    """``vehicle`` or ``robot``."""
    spawn_t_s: float
    """Time the agent enters, s, in [0, 10]."""
    route: int
    """Lane index (vehicles) or corridor index (robots) in the map."""
    direction: int
    """+1 or -1. For a vehicle it must match its lane; for a robot, +1 runs the corridor from
    its start to its end."""
    speed_mps: float
    """Initial speed, within the class's bounds."""

    def to_json(self) -> dict:
        key = "lane" if self.kind == "vehicle" else "corridor"
        return {
            "kind": self.kind,
            "spawn_t_s": self.spawn_t_s,
            key: self.route,
            "direction": self.direction,
            "speed_mps": self.speed_mps,
        }


@dataclass(frozen=True)
class Scenario:
    """The traffic of one episode."""

    agents: tuple[AgentSpec, ...]
    density: str = "custom"
    """Name of the generator that made it, or ``custom``."""
    seed: int = 0
    """Seed of the generator; also seeds any randomness of this episode."""
    notes: dict = field(default_factory=dict, compare=False)
    """Free-form provenance (e.g. what falsification campaign found it)."""

    @property
    def vehicles(self) -> tuple[AgentSpec, ...]:
        return tuple(a for a in self.agents if a.kind == "vehicle")

    @property
    def robots(self) -> tuple[AgentSpec, ...]:
        return tuple(a for a in self.agents if a.kind == "robot")

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "density": self.density,
            "seed": self.seed,
            "agents": [a.to_json() for a in self.agents],
            "notes": self.notes,
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n")

    def validate(
        self,
        world: IntersectionMap | None = None,
        vehicle: VehicleParams | None = None,
        robot: RobotParams | None = None,
    ) -> Scenario:
        """Checks ranges, routes and spawn overlaps; raises ScenarioError naming the field."""
        world = world or arterial_map()
        vehicle = vehicle or VehicleParams()
        robot = robot or RobotParams()
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ScenarioError("seed", f"must be a non-negative integer, got {self.seed!r}")
        if not self.agents:
            raise ScenarioError("agents", "a scenario needs at least one agent")
        corridor_dirs: dict[int, tuple[int, int]] = {}
        for i, a in enumerate(self.agents):
            where = f"agents[{i}]"
            if a.kind not in ("vehicle", "robot"):
                raise ScenarioError(f"{where}.kind", f"must be 'vehicle' or 'robot', got {a.kind!r}")
            _check_number(f"{where}.spawn_t_s", a.spawn_t_s, 0.0, SPAWN_T_MAX_S)
            if a.direction not in (1, -1) or isinstance(a.direction, bool):
                raise ScenarioError(f"{where}.direction", f"must be +1 or -1, got {a.direction!r}")
            if a.kind == "vehicle":
                _check_index(f"{where}.lane", a.route, len(world.lanes), "lane")
                lane = world.lanes[a.route]
                if a.direction != lane.direction:
                    raise ScenarioError(
                        f"{where}.direction",
                        f"lane {a.route} ({lane.name}) runs in direction {lane.direction:+d}",
                    )
                _check_number(f"{where}.speed_mps", a.speed_mps, 0.0, vehicle.speed_max_mps)
            else:
                _check_index(f"{where}.corridor", a.route, len(world.corridors), "corridor")
                _check_number(f"{where}.speed_mps", a.speed_mps, 0.0, robot.speed_max_mps)
                seen = corridor_dirs.setdefault(a.route, (a.direction, i))
                if seen[0] != a.direction:
                    raise ScenarioError(
                        f"{where}.direction",
                        f"agents[{seen[1]}] travels corridor {a.route} in direction {seen[0]:+d};"
                        " robots cannot pass each other on a 1D corridor",
                    )
        _check_spawn_overlaps(self, world, vehicle, robot)
        return self

    @staticmethod
    def from_json(data: dict) -> Scenario:
        """Parses and validates; raises ScenarioError naming the first bad field."""
        if not isinstance(data, dict):
            raise ScenarioError("<root>", "a scenario file holds one JSON object")
        allowed = {"format", "version", "density", "seed", "agents", "notes"}
        _reject_unknown("<root>", data, allowed)
        if data.get("format", FORMAT) != FORMAT:
            raise ScenarioError("format", f"expected {FORMAT!r}, got {data['format']!r}")
        if data.get("version", VERSION) != VERSION:
            raise ScenarioError("version", f"expected {VERSION}, got {data['version']!r}")
        if "agents" not in data or not isinstance(data["agents"], list):
            raise ScenarioError("agents", "missing, or not a list")
        agents = []
        for i, raw in enumerate(data["agents"]):
            where = f"agents[{i}]"
            if not isinstance(raw, dict):
                raise ScenarioError(where, "each agent is a JSON object")
            kind = raw.get("kind")
            if kind not in ("vehicle", "robot"):
                raise ScenarioError(f"{where}.kind", f"must be 'vehicle' or 'robot', got {kind!r}")
            route_key = "lane" if kind == "vehicle" else "corridor"
            required = {"kind", "spawn_t_s", route_key, "direction", "speed_mps"}
            _reject_unknown(where, raw, required)
            for key in sorted(required - raw.keys()):
                raise ScenarioError(f"{where}.{key}", "missing")
            agents.append(
                AgentSpec(
                    kind=kind,
                    spawn_t_s=raw["spawn_t_s"],
                    route=raw[route_key],
                    direction=raw["direction"],
                    speed_mps=raw["speed_mps"],
                )
            )
        seed = data.get("seed", 0)
        density = data.get("density", "custom")
        if not isinstance(density, str):
            raise ScenarioError("density", f"must be a string, got {density!r}")
        notes = data.get("notes", {})
        if not isinstance(notes, dict):
            raise ScenarioError("notes", "must be a JSON object")
        return Scenario(tuple(agents), density=density, seed=seed, notes=notes).validate()

    @staticmethod
    def load(path: str | Path) -> Scenario:
        """Reads a scenario file; raises ScenarioError for malformed files."""
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ScenarioError("<file>", f"cannot read {path}: {exc.strerror}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ScenarioError("<file>", f"not valid JSON ({exc.msg} at line {exc.lineno})") from None
        return Scenario.from_json(data)


def _reject_unknown(where: str, data: dict, allowed: set[str]) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        prefix = "" if where == "<root>" else f"{where}."
        raise ScenarioError(f"{prefix}{unknown[0]}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _check_number(where: str, value, lo: float, hi: float) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ScenarioError(where, f"must be a finite number, got {value!r}")
    if not lo <= value <= hi:
        raise ScenarioError(where, f"must be in [{lo:g}, {hi:g}], got {value:g}")


def _check_index(where: str, value, n: int, what: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(where, f"must be an integer {what} index, got {value!r}")
    if not 0 <= value < n:
        raise ScenarioError(where, f"{what} {value} does not exist (valid: 0..{n - 1})")


def spawn_pose(spec: AgentSpec, world: IntersectionMap) -> tuple[tuple[float, float], float, float]:
    """Entry position (m), heading (rad) and route length (m) of an agent."""
    if spec.kind == "vehicle":
        lane = world.lanes[spec.route]
        return lane.start_xy_m, lane.heading_rad, lane.length_m
    cor = world.corridors[spec.route]
    if spec.direction > 0:
        return cor.start_xy_m, cor.heading_rad, cor.length_m
    return cor.end_xy_m, cor.heading_rad + math.pi, cor.length_m


def _spawn_conflict(
    agents: tuple[AgentSpec, ...],
    world: IntersectionMap,
    vehicle: VehicleParams,
    robot: RobotParams,
    only: int | None = None,
) -> tuple[int, int] | None:
    """The first (earlier i, later j) pair where j would spawn inside i, or None.

    The earlier agent is taken to keep its initial speed along its route (the scenario's own
    kinematics, before any control), and is checked at the later agent's spawn time. With
    ``only`` set, just the pairs involving that agent are checked. All pairs are tested in one
    vectorised call.
    """
    n = len(agents)
    if n < 2:
        return None
    poses = [spawn_pose(a, world) for a in agents]
    half = {"vehicle": (vehicle.length_m / 2, vehicle.width_m / 2), "robot": (robot.length_m / 2, robot.width_m / 2)}
    key = [(a.spawn_t_s, k) for k, a in enumerate(agents)]
    pairs = [
        (i, j) for i in range(n) for j in range(n) if i != j and key[i] < key[j] and (only is None or only in (i, j))
    ]
    if not pairs:
        return None
    d = torch.float64
    ii = torch.tensor([p[0] for p in pairs])
    jj = torch.tensor([p[1] for p in pairs])
    xy = torch.tensor([p[0] for p in poses], dtype=d)
    hd = torch.tensor([p[1] for p in poses], dtype=d)
    length = torch.tensor([p[2] for p in poses], dtype=d)
    speed = torch.tensor([a.speed_mps for a in agents], dtype=d)
    t0 = torch.tensor([a.spawn_t_s for a in agents], dtype=d)
    ext = torch.tensor([half[a.kind] for a in agents], dtype=d)
    travelled = speed[ii] * (t0[jj] - t0[ii])
    unit = torch.stack((torch.cos(hd[ii]), torch.sin(hd[ii])), -1)
    pos_i = xy[ii] + travelled[:, None] * unit
    hit = boxes_overlap(pos_i, hd[ii], ext[ii], xy[jj], hd[jj], ext[jj]) & (travelled < length[ii])
    if not bool(hit.any()):
        return None
    # Report the earliest-spawning offender, as a sequential check would.
    order = sorted(int(k) for k in torch.nonzero(hit)[:, 0])
    first = min(order, key=lambda k: (key[pairs[k][1]], key[pairs[k][0]]))
    return pairs[first]


def _check_spawn_overlaps(scen: Scenario, world, vehicle, robot) -> None:
    hit = _spawn_conflict(scen.agents, world, vehicle, robot)
    if hit is not None:
        i, j = hit
        raise ScenarioError(
            f"agents[{j}].spawn_t_s",
            f"spawns inside agents[{i}] (still at its entry at t = {scen.agents[j].spawn_t_s:g} s)",
        )


def generate(density: str, seed: int, world: IntersectionMap | None = None) -> Scenario:
    """Draws a scenario of the given density from a seed (deterministic).

    Spawn times are uniform on [0, 10] s; vehicle lanes and robot corridors uniform; each
    corridor gets one direction per scenario; initial speeds uniform on [50%, 100%] of the
    class's maximum. An agent whose spawn would overlap an earlier one is redrawn.
    """
    if density not in DENSITIES:
        raise ScenarioError("density", f"unknown density {density!r} (known: {', '.join(DENSITIES)})")
    world = world or arterial_map()
    vp, rp = VehicleParams(), RobotParams()
    rng = np.random.default_rng(seed)
    n_veh, n_rob = DENSITIES[density]
    cor_dir = rng.choice([-1, 1], size=len(world.corridors))
    agents: list[AgentSpec] = []
    plan = ["vehicle"] * n_veh + ["robot"] * n_rob
    for kind in plan:
        for _attempt in range(200):
            if kind == "vehicle":
                lane = int(rng.integers(len(world.lanes)))
                spec = AgentSpec(
                    "vehicle",
                    round(float(rng.uniform(0.0, SPAWN_T_MAX_S)), 3),
                    lane,
                    world.lanes[lane].direction,
                    round(float(rng.uniform(0.5, 1.0) * vp.speed_max_mps), 3),
                )
            else:
                cor = int(rng.integers(len(world.corridors)))
                spec = AgentSpec(
                    "robot",
                    round(float(rng.uniform(0.0, SPAWN_T_MAX_S)), 3),
                    cor,
                    int(cor_dir[cor]),
                    round(float(rng.uniform(0.5, 1.0) * rp.speed_max_mps), 3),
                )
            candidate = tuple(agents) + (spec,)
            if _spawn_conflict(candidate, world, vp, rp, only=len(candidate) - 1) is not None:
                continue
            agents.append(spec)
            break
        else:  # pragma: no cover - the densities leave ample room
            raise RuntimeError(f"could not place a {kind} without overlap (seed {seed})")
    return Scenario(tuple(agents), density=density, seed=seed).validate(world, vp, rp)
