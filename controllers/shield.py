"""Closed-loop shields: a nominal controller whose every action passes a safety filter.

``CBFShield(nominal, cfg)`` is a ``Controller`` (batch, state, obs) -> physical actions, so the
simulator runs it like any other controller (``dmps-verify simulate --controller cbf`` shields the
scripted baseline; ``--shield cbf`` shields a trained policy). Each agent slot of each scenario has
its own OSQP instance, warm-started from its previous decision.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from controllers.cbf import CBFConfig, CBFFilter, CBFResult
from controllers.scene import scene_from_state
from sim.config import SimConfig
from sim.spaces import denormalize_action, normalize_action, slot_action_bounds


@dataclass
class ShieldStats:
    decisions: int = 0
    modified: int = 0
    """Decisions where the filtered action differs from the nominal one by more than 1e-6."""
    relaxed: int = 0
    infeasible: int = 0
    solve_ms: list[float] = field(default_factory=list)

    def as_dict(self) -> dict:
        t = np.asarray(self.solve_ms) if self.solve_ms else np.full(1, np.nan)
        n = max(self.decisions, 1)
        return {
            "decisions": self.decisions,
            "modified_share": self.modified / n,
            "relaxed_share": self.relaxed / n,
            "infeasible_share": self.infeasible / n,
            "solve_ms_p50": float(np.median(t)),
            "solve_ms_p99": float(np.percentile(t, 99)),
        }


class CBFShield:
    """Wraps a nominal ``Controller`` with the CBF-QP filter of ``controllers.cbf``."""

    def __init__(self, nominal: Callable, sim_cfg: SimConfig, cfg: CBFConfig = CBFConfig()):
        self.nominal = nominal
        self.sim_cfg = sim_cfg
        self.cbf_cfg = cfg
        self.filters: dict[int, CBFFilter] = {}
        self.stats = ShieldStats()
        self.last: dict[tuple[int, int], CBFResult] = {}

    def __call__(self, batch, state, obs: torch.Tensor) -> torch.Tensor:
        phys = self.nominal(batch, state, obs)
        low, high = slot_action_bounds(self.sim_cfg, batch.is_vehicle, phys.dtype)
        norm = normalize_action(phys, low, high).clamp(-1.0, 1.0)
        out = norm.clone()
        active = state.active
        self.last = {}
        for b in torch.nonzero(active.any(-1))[:, 0].tolist():
            scene = scene_from_state(batch, state, b, self.sim_cfg)
            filt = self.filters.setdefault(b, CBFFilter(self.cbf_cfg))
            nom_b = norm[b].double().numpy()
            for i, r in filt.filter_scene(scene, nom_b).items():
                self.last[(b, i)] = r
                out[b, i] = torch.as_tensor(r.action, dtype=out.dtype)
                s = self.stats
                s.decisions += 1
                s.modified += bool(np.abs(r.action - nom_b[i]).max() > 1e-6)
                s.relaxed += r.status == "relaxed"
                s.infeasible += r.infeasible
                s.solve_ms.append(r.solve_ms)
        return torch.where(active[..., None], denormalize_action(out, low, high), phys)
