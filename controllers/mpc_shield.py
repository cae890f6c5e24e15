"""A receding-horizon NMPC shield for one agent, and closed-loop runs against known trajectories.

Each step the shield solves the NMPC of ``controllers.nmpc`` from the agent's current state
(warm-started from its previous solution), executes the first input, and keeps the plan. When a
solve fails it executes the next input of the last feasible plan, and brakes fully once that plan
is used up. With exact predictions (the other agents follow fixed, known trajectories) and a plan
that covers the rest of the run, the kept plan stays feasible, so the shielded agent's disc cover,
and with it its box, stays clear at every step, and between steps too (the sample distances of
``controllers.nmpc.sample_distance``): the closed-loop property ``tests/test_mpc_shield`` checks with FCL.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.nmpc import MPCProblem, NMPCConfig, _rollout, solve_start, solver_configs


@dataclass
class MPCShield:
    """Keeps the last feasible plan of one agent (module doc)."""

    cfg: NMPCConfig
    plan: np.ndarray | None = None
    """(H, 2) inputs of the last feasible solution."""
    used: int = 0
    """Inputs of ``plan`` executed since it was solved."""
    out: dict | None = None
    kept: int = 0
    """Steps that fell back to the kept plan."""
    braked: int = 0
    """Steps that fell back to full braking."""

    def act(self, p: MPCProblem) -> np.ndarray:
        """The input (2,) to execute now, normalised units. Each solver of ``cfg.solver`` in turn (IPOPT first
        under ``"ipopt+fatrop"``) tries the shifted last solution, then holding the nominal, then braking."""
        brake = np.array([-1.0, p.nominal[1] if p.is_vehicle else 0.0])
        tries = []
        for one in solver_configs(self.cfg):
            tries += [(one, p.nominal, self.out)] if self.out is not None else []
            tries += [(one, p.nominal, None), (one, brake, None)]
        for cfg, guess, warm in tries:
            rec, out = solve_start(p, guess, cfg, warm_from=warm)
            if rec.feasible:
                self.plan, self.used, self.out = out["controls"], 1, out
                return self.plan[0].copy()
        self.out = None
        if self.plan is not None and self.used < len(self.plan):
            self.kept += 1
            self.used += 1
            return self.plan[self.used - 1].copy()
        self.braked += 1
        return np.array([-1.0, 0.0])


def step_ego(p: MPCProblem, u: np.ndarray) -> tuple[np.ndarray, float]:
    """The ego's next pose (3,) and speed under input ``u`` with the simulator's exact model."""
    poses, speeds = _rollout(p, np.asarray(u, float)[None])
    return poses[1], float(speeds[1])
