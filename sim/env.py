"""The batched intersection environment: B scenarios at once, each with N agent slots.

A thin holder around the pure step (``sim.step``) and the sensors (``sim.sensors``): it keeps
the current ``ScenarioBatch`` and ``SimState``, processes the batch in chunks, and resets all
scenarios or one index. The simulator itself is deterministic; each scenario's randomness is
drawn from its own seed when it is generated, so a trajectory never depends on batch size or
order.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from sim.config import SimConfig
from sim.geometry import pairwise_signed_distance
from sim.map import IntersectionMap, arterial_map
from sim.scenario import DENSITIES, Scenario
from sim.sensors import lidar_scan, object_list, proprioception
from sim.spaces import obs_dim
from sim.state import ScenarioBatch, SimState, build_batch, initial_state
from sim.step import StepInfo, Stepper


def _cat(items: list, dim: int = 0):
    """Concatenates dataclasses (or dicts) of batched tensors along the batch dimension."""
    first = items[0]
    if isinstance(first, torch.Tensor):
        return torch.cat(items, dim)
    if isinstance(first, dict):
        return {k: _cat([it[k] for it in items]) for k in first}
    out = {}
    for f in dataclasses.fields(first):
        vals = [getattr(it, f.name) for it in items]
        out[f.name] = _cat(vals) if f.metadata.get("batched", True) else vals[0]
    return dataclasses.replace(first, **out)


@dataclass(frozen=True)
class StepResult:
    obs: torch.Tensor
    """(B, N, O) observations after the step."""
    reward: torch.Tensor
    """(B, N) total reward."""
    terms: dict[str, torch.Tensor]
    """Each reward term, (B, N)."""
    acted: torch.Tensor
    """(B, N) agents that were active during the step."""
    done: torch.Tensor
    """(B,) episode over."""
    info: StepInfo


class IntersectionEnv:
    """Vectorised simulator of the arterial intersection.

    Args:
        cfg: simulator configuration (dt, sensors, reward weights, ...).
        n_vehicles, n_robots: slot counts; default the dense maximum (10 + 15).
        dtype: float dtype of the state (float64 for exactness tests).
        world: the map; default ``arterial_map()``.
        compile: compile the pairwise geometry and LiDAR kernels with ``torch.compile``.
    """

    def __init__(
        self,
        cfg: SimConfig | None = None,
        n_vehicles: int = DENSITIES["dense"][0],
        n_robots: int = DENSITIES["dense"][1],
        dtype: torch.dtype = torch.float32,
        world: IntersectionMap | None = None,
        compile: bool = False,
    ):
        self.cfg = cfg or SimConfig()
        self.world = world or arterial_map()
        self.n_vehicles, self.n_robots = n_vehicles, n_robots
        self.n_slots = n_vehicles + n_robots
        self.dtype = dtype
        self.is_vehicle = torch.arange(self.n_slots) < n_vehicles
        pair, lidar = pairwise_signed_distance, lidar_scan
        if compile:
            pair = torch.compile(pairwise_signed_distance, dynamic=False)
            lidar = torch.compile(lidar_scan, dynamic=False)
        self._lidar = lidar
        self.stepper = Stepper(self.cfg, self.is_vehicle, dtype, pairwise_fn=pair)
        self.batch: ScenarioBatch | None = None
        self.state: SimState | None = None

    @property
    def obs_dim(self) -> int:
        return obs_dim(self.cfg)

    @property
    def num_envs(self) -> int:
        return 0 if self.batch is None else self.batch.present.shape[0]

    def _build(self, scenarios: list[Scenario]) -> ScenarioBatch:
        for s in scenarios:
            s.validate(self.world, self.cfg.vehicle, self.cfg.robot)
        return build_batch(scenarios, self.world, self.cfg, self.n_vehicles, self.n_robots, self.dtype)

    def _chunks(self):
        b, c = self.num_envs, self.cfg.chunk_size
        return [slice(i, min(i + c, b)) for i in range(0, b, c)]

    def reset(self, scenarios: list[Scenario]) -> torch.Tensor:
        """Starts one episode per scenario (B = len(scenarios)). Returns (B, N, O) observations."""
        if not scenarios:
            raise ValueError("reset needs at least one scenario")
        self.batch = self._build(list(scenarios))
        state = initial_state(self.batch)
        self.state = self.stepper.spawn(self.batch, state, torch.ones(len(scenarios), dtype=torch.bool))
        return self.observe()

    def reset_at(self, index: int, scenario: Scenario) -> torch.Tensor:
        """Restarts scenario ``index`` alone with a new scenario. Returns all observations."""
        if self.batch is None:
            raise RuntimeError("reset_at before reset")
        if not 0 <= index < self.num_envs:
            raise IndexError(f"env index {index} out of range (B = {self.num_envs})")
        one = self._build([scenario])
        fresh = initial_state(one)
        fresh = self.stepper.spawn(one, fresh, torch.ones(1, dtype=torch.bool))

        def put(full, part):
            out = {}
            for f in dataclasses.fields(full):
                if not f.metadata.get("batched", True):
                    continue
                t = getattr(full, f.name).clone()
                t[index] = getattr(part, f.name)[0]
                out[f.name] = t
            return dataclasses.replace(full, **out)

        self.batch = put(self.batch, one)
        self.state = put(self.state, fresh)
        return self.observe()

    def observe(self) -> torch.Tensor:
        """(B, N, O) observations of the current state; zeros for inactive slots."""
        parts = [self._observe(self.batch.select(sl), self.state.select(sl)) for sl in self._chunks()]
        return torch.cat(parts, 0)

    def _observe(self, batch: ScenarioBatch, state: SimState) -> torch.Tensor:
        cfg = self.cfg
        feats = [
            proprioception(state, batch, cfg, self.stepper.low, self.stepper.high),
            object_list(state, batch, cfg).flatten(-2),
        ]
        if cfg.lidar_beams > 0:
            scan = self._lidar(
                state.pos_m, state.heading_rad, batch.half_extent_m, state.active, cfg.lidar_beams, cfg.lidar_range_m
            )
            feats.append(scan / cfg.lidar_range_m)
        if cfg.clock_feature:
            left = 1.0 - state.step.to(state.speed_mps.dtype) / cfg.max_steps
            feats.append(left.clamp(0.0, 1.0)[:, None, None].expand(-1, state.speed_mps.shape[1], 1))
        obs = torch.cat(feats, -1)
        return torch.where(state.active[..., None], obs, 0.0)

    def step(self, action: torch.Tensor, observe: bool = True) -> StepResult:
        """Advances all scenarios by dt. ``action``: (B, N, 2) physical units."""
        if self.state is None:
            raise RuntimeError("step before reset")
        if action.shape != (self.num_envs, self.n_slots, 2):
            raise ValueError(f"action must have shape {(self.num_envs, self.n_slots, 2)}, got {tuple(action.shape)}")
        states, infos, obs = [], [], []
        for sl in self._chunks():
            b_part = self.batch.select(sl)
            s_part, info = self.stepper.step(b_part, self.state.select(sl), action[sl])
            states.append(s_part)
            infos.append(info)
            if observe:
                obs.append(self._observe(b_part, s_part))
        self.state = _cat(states)
        info = _cat(infos)
        return StepResult(
            obs=torch.cat(obs, 0) if observe else torch.empty(0),
            reward=info.total_reward,
            terms=info.reward,
            acted=info.acted,
            done=info.done,
            info=info,
        )

    def done(self) -> torch.Tensor:
        return self.stepper.done(self.state)
