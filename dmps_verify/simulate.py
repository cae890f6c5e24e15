"""Running episodes of the simulator under a controller, and collecting metrics."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from controllers.scripted import scripted_action
from sim.config import SimConfig
from sim.env import IntersectionEnv
from sim.metrics import AgentOutcomes, merge, outcomes, summarize
from sim.scenario import DENSITIES, Scenario, generate
from sim.state import ScenarioBatch, SimState, on_map_of

Controller = Callable[[ScenarioBatch, SimState, torch.Tensor], torch.Tensor]
"""Maps (batch, state, observations (B, N, O)) to actions (B, N, 2) in physical units."""


def make_controller(name: str, cfg: SimConfig, checkpoint_dir: str | None = None) -> Controller:
    """Controllers known to the CLI by name.

    ``scripted`` and ``zero`` need nothing; ``cbf`` is the scripted controller behind the CBF-QP;
    ``policy`` loads ``checkpoint_dir`` (default: the
    shipped DMPS-MAPPO model); a variant name (``dmps``, ``vanilla``, ...) loads that variant's
    first shipped seed.
    """
    if name == "scripted":
        return lambda batch, state, obs: scripted_action(batch, state, cfg)
    if name == "cbf":
        from controllers.shield import CBFShield

        return CBFShield(lambda batch, state, obs: scripted_action(batch, state, cfg), cfg)
    if name == "zero":
        return lambda batch, state, obs: torch.zeros(*state.speed_mps.shape, 2, dtype=state.speed_mps.dtype)
    from controllers.variants import VARIANTS
    from dmps_verify.policies import default_policy, load_policy, shipped_seeds

    if name == "policy":
        return load_policy(checkpoint_dir) if checkpoint_dir else default_policy()
    if name in VARIANTS:
        seeds = shipped_seeds(name)
        if not seeds:
            raise ValueError(
                f"no shipped checkpoint for {name!r}; train one or pass --controller policy --checkpoint DIR"
            )
        return load_policy(seeds[0])
    raise ValueError(f"unknown controller {name!r} (known: scripted, zero, policy, {', '.join(VARIANTS)})")


def scenarios_for(spec: str, episodes: int, seed: int) -> list[Scenario]:
    """``spec`` is a density name (one scenario per episode, seeds seed, seed+1, ...) or a file."""
    if spec in DENSITIES:
        return [generate(spec, seed + k) for k in range(episodes)]
    scen = Scenario.load(spec)
    return [scen] * episodes


@dataclass(frozen=True)
class Trace:
    """A recorded episode, for rendering and exact re-checks."""

    poses: np.ndarray
    """(T, N, 3) x, y, heading."""
    status: np.ndarray
    """(T, N) status codes."""
    is_vehicle: np.ndarray
    half: np.ndarray

    def on_map(self) -> np.ndarray:
        """(T, N) ``on_map_of`` this trace's status codes."""
        return on_map_of(self.status)


@dataclass(frozen=True)
class RunResult:
    metrics: dict
    outcomes: AgentOutcomes
    traces: dict[int, Trace]


def run_episodes(
    scenarios: list[Scenario],
    controller: Controller,
    cfg: SimConfig | None = None,
    batch_size: int = 64,
    record: Iterable[int] = (),
    progress: Callable[[int], None] | None = None,
) -> RunResult:
    """Runs every scenario to its end in vectorised batches; returns metrics and traces.

    Args:
        record: indices of scenarios whose trajectories are kept.
        progress: called with the number of episodes completed after each batch.
    """
    cfg = cfg or SimConfig()
    n_v = max(len(s.vehicles) for s in scenarios)
    n_r = max(len(s.robots) for s in scenarios)
    record = set(record)
    parts, traces = [], {}
    term_sums: dict[str, float] = {}
    for start in range(0, len(scenarios), batch_size):
        chunk = scenarios[start : start + batch_size]
        env = IntersectionEnv(cfg, n_v, n_r)
        obs = env.reset(chunk)
        keep = [k for k in range(len(chunk)) if start + k in record]
        frames: dict[int, list] = {k: [] for k in keep}
        _snapshot(env, keep, frames)
        while not bool(env.done().all()):
            res = env.step(controller(env.batch, env.state, obs))
            obs = res.obs
            for name, value in res.terms.items():
                term_sums[name] = term_sums.get(name, 0.0) + float(value.sum())
            _snapshot(env, keep, frames)
        parts.append(outcomes(env.batch, env.state, cfg.dt_s, episode_offset=start, energy=cfg.energy))
        for k in keep:
            traces[start + k] = Trace(
                poses=np.stack([f[0] for f in frames[k]]),
                status=np.stack([f[1] for f in frames[k]]),
                is_vehicle=env.is_vehicle.numpy(),
                half=env.batch.half_extent_m.numpy(),
            )
        if progress:
            progress(min(start + batch_size, len(scenarios)))
    out = merge(parts)
    metrics = summarize(out, len(scenarios))
    n_agents = max(int(out.spawned.sum()), 1)
    # Each reward term on its own: the mean return of that term per spawned agent.
    metrics["reward_terms_per_agent"] = {k: v / n_agents for k, v in term_sums.items()}
    return RunResult(metrics=metrics, outcomes=out, traces=traces)


def _snapshot(env: IntersectionEnv, keep: list[int], frames: dict[int, list]) -> None:
    st = env.state
    pose = torch.cat((st.pos_m, st.heading_rad[..., None]), -1)
    for k in keep:
        frames[k].append((pose[k].numpy().copy(), st.status[k].numpy().copy()))


def write_metrics(metrics: dict, out_dir: str | Path) -> Path:
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "metrics.json"
    path.write_text(json.dumps(metrics, indent=2) + "\n")
    return path
