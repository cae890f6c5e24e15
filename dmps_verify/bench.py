"""Benchmarks. ``bench sim``: agent-steps per second of our simulator against VMAS, side by side.

An agent-step is one agent slot advanced by one step: B scenarios x N slots per batched step,
for both simulators (VMAS's agents are always active; ours counts every slot, active or not,
since the vectorised step computes them all).
"""

from __future__ import annotations

import platform
import statistics
import time
from collections.abc import Callable

import torch

from sim.config import SimConfig
from sim.env import IntersectionEnv
from sim.scenario import generate

N_AGENTS = 25


def _time_steps(step: Callable[[], None], steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return time.perf_counter() - t0


def ours_agent_steps_per_s(
    b: int, lidar: bool, steps: int, repeats: int, compile: bool, chunk_size: int = 64
) -> tuple[float, float]:
    """Median agent-steps/s over repeats, and the mean share of active slots while timed."""
    cfg = SimConfig(lidar_beams=32 if lidar else 0, chunk_size=chunk_size)
    env = IntersectionEnv(cfg, compile=compile)
    scenarios = [generate("dense", seed) for seed in range(b)]
    action = torch.zeros(b, env.n_slots, 2)
    action[..., 0] = 0.5
    rates, active = [], []
    for r in range(repeats + 1):  # the first round warms up (and compiles)
        env.reset(scenarios)
        for _ in range(100):  # t = 10 s: every agent is due, most are on the map
            env.step(action)
        active.append(float(env.state.active.float().mean()))
        dt = _time_steps(lambda: env.step(action), steps)
        if r > 0:
            rates.append(b * env.n_slots * steps / dt)
    return statistics.median(rates), statistics.mean(active[1:])


def vmas_agent_steps_per_s(b: int, lidar: bool, steps: int, repeats: int) -> float | None:
    """VMAS ``navigation`` on CPU with 25 agents; None when VMAS is not installed."""
    try:
        import vmas
    except ImportError:
        return None
    env = vmas.make_env(
        "navigation",
        num_envs=b,
        device="cpu",
        continuous_actions=True,
        seed=0,
        n_agents=N_AGENTS,
        # VMAS ties its LiDAR to collisions, so "off" keeps a single ray.
        n_lidar_rays=32 if lidar else 1,
        world_spawning_x=6,
        world_spawning_y=6,
    )
    env.reset()
    actions = [torch.zeros(b, 2) for _ in env.agents]
    rates = []
    for r in range(repeats + 1):
        dt = _time_steps(lambda: env.step(actions), steps)
        if r > 0:
            rates.append(b * N_AGENTS * steps / dt)
    return statistics.median(rates)


def bench_sim(
    batch_sizes=(1, 64, 256),
    steps: int = 20,
    repeats: int = 3,
    compile: bool = True,
    peer: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Runs the side-by-side simulator benchmark; returns the JSON-ready result."""
    torch.set_num_threads(min(torch.get_num_threads(), 2) or 1)
    ours, peer_rates, active = {}, {}, {}
    for b in batch_sizes:
        for lidar in (True, False):
            key = f"B{b}_{'lidar' if lidar else 'nolidar'}"
            if progress:
                progress(f"ours {key}")
            ours[key], active[key] = ours_agent_steps_per_s(b, lidar, steps, repeats, compile)
            if peer:
                if progress:
                    progress(f"vmas {key}")
                peer_rates[key] = vmas_agent_steps_per_s(b, lidar, steps, repeats)
    ratio = None
    if peer and peer_rates.get("B256_lidar"):
        ratio = ours.get("B256_lidar", 0.0) / peer_rates["B256_lidar"]
    return {
        "agent_steps_per_s": ours,
        "vmas_agent_steps_per_s": peer_rates,
        "ratio_b256_lidar": ratio,
        "active_slot_share": active,
        "settings": {
            "steps": steps,
            "repeats": repeats,
            "compile": compile,
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            "scenario": "dense (10 vehicles + 15 robots), 32 LiDAR beams when on",
            "vmas": "navigation, n_agents=25, n_lidar_rays=32 (1 when off), world_spawning_x=y=6",
        },
    }


def _dense_observations(b: int, steps: int = 100) -> tuple[torch.Tensor, torch.Tensor]:
    """Real observations of b dense scenes at t = 10 s under the scripted controller, and the
    per-slot component mask."""
    from controllers.scripted import scripted_action

    env = IntersectionEnv(SimConfig())
    obs = env.reset([generate("dense", 1000 + s) for s in range(b)])
    for _ in range(steps):
        obs = env.step(scripted_action(env.batch, env.state, env.cfg)).obs
    return obs, (env.stepper.high > env.stepper.low).float()


def _percentiles(samples_s: list[float]) -> dict:
    t = torch.tensor(samples_s) * 1e3
    return {
        "p50_ms": float(t.quantile(0.5)),
        "p90_ms": float(t.quantile(0.9)),
        "p99_ms": float(t.quantile(0.99)),
        "n": len(samples_s),
    }


def bench_dmps(shipped_latent: int = 64, shipped_hidden: int = 64, repeats: int = 300, batch: int = 256) -> dict:
    """Latency of one DMPS correction for a dense scene (25 agents), and batched throughput.

    Sizes: the paper's preset (latent 256, hidden 256) and the shipped size. Both gradient
    methods are timed: ``forward`` (the default, forward-mode tangents) and ``autograd``.
    """
    from controllers.dmps import PAPER_PRESET, DMPSConfig, DMPSModel, correct

    torch.set_num_threads(min(torch.get_num_threads(), 2) or 1)
    obs1, mask = _dense_observations(1)
    obs_b, _ = _dense_observations(batch)
    out: dict = {}
    sizes = {
        "latent_256": (PAPER_PRESET["latent_dim"], PAPER_PRESET["hidden_dim"]),
        "shipped": (shipped_latent, shipped_hidden),
    }
    for key, (latent, hidden) in sizes.items():
        torch.manual_seed(0)
        model = DMPSModel(DMPSConfig(obs_dim=obs1.shape[-1], latent_dim=latent, hidden_dim=hidden))
        a1 = torch.zeros(obs1.shape[:-1] + (2,))
        ab = torch.zeros(obs_b.shape[:-1] + (2,))
        for method in ("forward", "autograd"):
            for _ in range(20):
                correct(model, obs1, a1, mask, method=method)
            lat = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                correct(model, obs1, a1, mask, method=method)
                lat.append(time.perf_counter() - t0)
            thr = []
            for _ in range(5):
                t0 = time.perf_counter()
                correct(model, obs_b, ab, mask, method=method)
                thr.append(obs_b.shape[0] * obs_b.shape[1] / (time.perf_counter() - t0))
            rec = _percentiles(lat)
            rec["batched_agent_steps_per_s"] = statistics.median(thr)
            rec.update({"latent_dim": latent, "hidden_dim": hidden, "agents": obs1.shape[1], "batch_scenes": batch})
            if method == "forward":
                out[key] = rec
            else:
                out[f"{key}_autograd"] = rec
    out["settings"] = {"threads": torch.get_num_threads(), "torch": torch.__version__, "horizon": 10}
    return out
