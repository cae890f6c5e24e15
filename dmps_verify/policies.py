"""Trained MAPPO policies as controllers for the episode runner, loaded from checkpoints.

Evaluation acts deterministically: the Gaussian mean (continuous variants) or the most likely
allowed action (AM-MAPPO). DMPS variants apply their safety layer to that action, exactly as in
training: the gradient step (``dmps``, ``dmps-no-pred``) or the fixed push (``dmps-no-grad``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from controllers.action_mask import ROBOT_BRAKE_INDEX, VEHICLE_BRAKE_INDEX, action_mask, robot_actions, vehicle_actions
from controllers.dmps import CorrectionResult, correct
from controllers.variants import variant_spec
from dmps_verify import checkpoint
from dmps_verify.train import Agents, TrainArgs, effective_action, step_mask
from sim.config import SimConfig
from sim.spaces import denormalize_action, slot_action_bounds, slot_speed_max

MODELS_DIR = Path(__file__).parent / "models"
"""Shipped checkpoints: ``models/<variant>/seed<k>/final.{safetensors,json}``."""


@dataclass
class LoadedPolicy:
    """A trained policy; call it as a ``Controller``."""

    variant: str
    args: TrainArgs
    agents: Agents
    cfg: SimConfig
    n_vehicles: int
    """Vehicle slots of the training layout (a call takes its split from the batch it is given)."""
    sha256: str = ""
    """SHA-256 of the checkpoint's safetensors file, checked when it was loaded: what names the policy."""
    last_correction: CorrectionResult | None = None

    @torch.no_grad()
    def nominal(self, obs: torch.Tensor, n_vehicles: int | None = None) -> torch.Tensor:
        """(B, N, 2) the policy's deterministic action in normalised units (continuous variants).

        ``n_vehicles``: vehicle slots of ``obs`` (vehicles first, as ``sim.state`` lays them out);
        default the training layout's. The actors are shared per class, so any split works."""
        nv = self.n_vehicles if n_vehicles is None else n_vehicles
        mv = self.agents.actor_v.mean(obs[:, :nv])
        mr = self.agents.actor_r.mean(obs[:, nv:])
        return torch.cat((mv, torch.cat((mr, torch.zeros_like(mr)), -1)), 1).clamp(-1.0, 1.0)

    @torch.no_grad()
    def executed_nominal(self, batch, state, obs: torch.Tensor) -> torch.Tensor:
        """(B, N, 2) ``nominal`` as the safety layer receives it. Under ``TrainArgs.effective_nominal`` the
        acceleration of each active agent is clipped to what the dynamics can do at its speed
        (``dmps_verify.train.effective_action``), as in training: the motion is the same, and the latent
        model was trained on such commands only."""
        nv = int(batch.is_vehicle.sum())
        a = self.nominal(obs, nv)
        if not (self.args.effective_nominal and variant_spec(self.variant).uses_dmps_model):
            return a
        low, high = slot_action_bounds(self.cfg, batch.is_vehicle, obs.dtype)
        vmax = slot_speed_max(self.cfg, batch.is_vehicle, obs.dtype)
        eff = effective_action(a, low, high, state.speed_mps.to(obs.dtype), vmax, self.cfg.dt_s)
        return torch.where(state.active[..., None], eff, a)

    def correction_mask(self, is_vehicle: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
        """(..., 2) the mask ``controllers.dmps.correct`` takes for agents of the given classes and action
        bounds: 1 on each used component, scaled by the step the checkpoint trained with
        (``TrainArgs.vehicle_steer_step``, ``robot_step``; both 1 for the shipped models)."""
        used = (high > low).to(low.dtype)
        return step_mask(used, is_vehicle, self.args.vehicle_steer_step, self.args.robot_step)

    def __call__(self, batch, state, obs: torch.Tensor) -> torch.Tensor:
        spec = variant_spec(self.variant)
        low, high = slot_action_bounds(self.cfg, batch.is_vehicle, obs.dtype)
        nv = int(batch.is_vehicle.sum())  # this batch's layout, whatever density it was trained at
        if spec.discrete:
            with torch.no_grad():
                mv, mr = action_mask(batch, state, self.cfg)
                any_v, any_r = mv.any(-1, keepdim=True), mr.any(-1, keepdim=True)
                iv = self.agents.actor_v.dist(obs[:, :nv], mv | ~any_v).probs.argmax(-1)
                ir = self.agents.actor_r.dist(obs[:, nv:], mr | ~any_r).probs.argmax(-1)
                iv = torch.where(any_v[..., 0], iv, VEHICLE_BRAKE_INDEX)
                ir = torch.where(any_r[..., 0], ir, ROBOT_BRAKE_INDEX)
                return torch.cat((vehicle_actions()[iv], robot_actions()[ir]), 1).to(obs.dtype)
        a = self.executed_nominal(batch, state, obs)
        if spec.correction == "gradient":
            res = correct(self.agents.dmps, obs, a, self.correction_mask(batch.is_vehicle, low, high))
            self.last_correction = res
            a = torch.where(state.active[..., None], res.corrected, a)
        elif spec.correction == "fixed":
            with torch.no_grad():
                cost = self.agents.dmps.trajectory_cost(obs, a)
            pushed = a.clone()
            pushed[..., 0] = (pushed[..., 0] - self.args.fixed_push).clamp(-1.0, 1.0)
            a = torch.where(((cost > self.args.push_threshold) & state.active)[..., None], pushed, a)
        return denormalize_action(a, low, high)


def load_policy(directory: str | Path, name: str = "final") -> LoadedPolicy:
    """Loads a training checkpoint (raises ``CheckpointError`` on a bad file)."""
    state, info, digest = checkpoint.load_verified(directory, name)
    # Checkpoints from before the encounter features observed the 9 raw object features only, those
    # from before the curriculum were trained in their density throughout, and those from before the
    # object ranking listed the nearest agents now.
    args = TrainArgs(**{"encounter_features": False, "curriculum": "", "object_ranking": "distance", **info["args"]})
    spec = variant_spec(args.variant)
    agents = Agents(args, info["obs_dim"], info["n_slots"], spec.discrete, spec.horizon)
    try:
        agents.load_state_dict(state["agents"])
    except (RuntimeError, KeyError) as exc:
        raise checkpoint.CheckpointError(
            f"{directory}/{name}: weights do not fit the recorded config ({exc})"
        ) from None
    agents.eval()
    cfg = args.sim_config(spec)
    return LoadedPolicy(args.variant, args, agents, cfg, info["n_vehicles"], sha256=digest)


def shipped_seeds(variant: str, root: Path = MODELS_DIR) -> list[Path]:
    """The shipped checkpoint folders of a variant, by seed."""
    base = root / variant
    return sorted(p for p in base.glob("seed*") if (p / "final.json").exists()) if base.exists() else []


def default_policy(root: Path = MODELS_DIR) -> LoadedPolicy:
    """The DMPS-MAPPO checkpoint ``dmps-verify`` uses by default (its first shipped seed)."""
    seeds = shipped_seeds("dmps", root)
    if not seeds:
        raise checkpoint.CheckpointError(f"no shipped DMPS-MAPPO checkpoint under {root / 'dmps'}")
    return load_policy(seeds[0])
