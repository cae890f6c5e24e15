"""PettingZoo ``ParallelEnv`` over one scenario of the batched simulator.

Agents are named ``vehicle_<k>`` and ``robot_<k>``. Every agent of the scenario is listed from
the reset on; before its spawn time it waits (its observation's ``active`` feature is 0 and its
action is ignored). An agent is terminated when it finishes, collides or leaves the road, and
truncated at the episode limit.
"""

from __future__ import annotations

import numpy as np
import torch
from pettingzoo import ParallelEnv

from sim.config import SimConfig
from sim.env import IntersectionEnv
from sim.scenario import Scenario, generate
from sim.spaces import action_space, observation_space
from sim.state import ACTIVE, WAITING


class IntersectionParallelEnv(ParallelEnv):
    """One intersection episode as a PettingZoo parallel environment.

    Args:
        scenario: a fixed scenario, or None to draw one of ``density`` from the reset seed.
        density: density of drawn scenarios.
        cfg: simulator configuration.
    """

    metadata = {"name": "dmps_intersection_v0", "render_modes": []}

    def __init__(self, scenario: Scenario | None = None, density: str = "light", cfg: SimConfig | None = None):
        self.cfg = cfg or SimConfig()
        self.density = density
        self.fixed = scenario
        probe = scenario or generate(density, 0)
        self.n_vehicles, self.n_robots = len(probe.vehicles), len(probe.robots)
        self.possible_agents = [f"vehicle_{k}" for k in range(self.n_vehicles)] + [
            f"robot_{k}" for k in range(self.n_robots)
        ]
        self._slot = {name: k for k, name in enumerate(self.possible_agents)}
        obs_space = observation_space(self.cfg)
        self._obs_spaces = {a: obs_space for a in self.possible_agents}
        self._act_spaces = {
            a: action_space(self.cfg, "vehicle" if a.startswith("vehicle") else "robot") for a in self.possible_agents
        }
        self.sim = IntersectionEnv(self.cfg, self.n_vehicles, self.n_robots, dtype=torch.float32)
        self.agents: list[str] = []
        self._seed = 0

    def observation_space(self, agent):
        return self._obs_spaces[agent]

    def action_space(self, agent):
        return self._act_spaces[agent]

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._seed = int(seed)
        scen = self.fixed or generate(self.density, self._seed)
        obs = self.sim.reset([scen])[0].numpy()
        self.agents = list(self.possible_agents)
        return {a: obs[self._slot[a]] for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        act = torch.zeros(1, self.sim.n_slots, 2)
        for name, a in actions.items():
            a = np.asarray(a, dtype=np.float32).reshape(-1)
            act[0, self._slot[name], : a.shape[0]] = torch.from_numpy(a)
        res = self.sim.step(act)
        obs = res.obs[0].numpy()
        rew = res.reward[0].numpy()
        status = self.sim.state.status[0]
        time_up = bool(self.sim.state.step[0] >= self.cfg.max_steps)
        out_obs, out_rew, term, trunc, info = {}, {}, {}, {}, {}
        for a in self.agents:
            k = self._slot[a]
            alive = int(status[k]) in (WAITING, ACTIVE)
            out_obs[a] = obs[k]
            out_rew[a] = float(rew[k])
            term[a] = not alive
            trunc[a] = alive and time_up
            info[a] = {t: float(v[0, k]) for t, v in res.terms.items()}
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        return out_obs, out_rew, term, trunc, info
