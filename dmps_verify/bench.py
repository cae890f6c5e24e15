"""Benchmarks. ``bench sim``: agent-steps per second of our simulator against VMAS, side by side.

An agent-step is one agent slot advanced by one step: B scenarios x N slots per batched step,
for both simulators (VMAS's agents are always active; ours counts every slot, active or not,
since the vectorised step computes them all).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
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
    env, obs, _ = next(_safety_states(b, steps, 1, first_seed=1000))
    return obs, (env.stepper.high > env.stepper.low).float()


def _percentiles(samples_s: list[float]) -> dict:
    t = torch.tensor(samples_s) * 1e3
    return {
        "p50_ms": float(t.quantile(0.5)),
        "p90_ms": float(t.quantile(0.9)),
        "p99_ms": float(t.quantile(0.99)),
        "n": len(samples_s),
    }


def shipped_dmps_size() -> tuple[int, int, int]:
    """(latent, hidden, H) of the shipped DMPS-MAPPO checkpoint; (64, 64, 10) when none is shipped."""
    from dmps_verify.checkpoint import CheckpointError
    from dmps_verify.policies import default_policy

    try:
        cfg = default_policy().agents.dmps.cfg
    except CheckpointError:
        return 64, 64, 10
    return cfg.latent_dim, cfg.hidden_dim, cfg.horizon


def bench_dmps(
    shipped: tuple[int, int, int] | None = None, repeats: int = 300, batch: int = 256, batched_calls: int = 30
) -> dict:
    """Latency of one DMPS correction for a dense scene (25 agents), and batched throughput: the median over
    ``batched_calls`` corrections of ``batch`` dense scenes, after 3 untimed ones.

    Sizes: the paper's preset (latent 256, hidden 256, H = 10) and the shipped size, ``shipped`` =
    (latent, hidden, H), by default read from the shipped checkpoint (``shipped_dmps_size``). Every
    gradient method is timed: ``adjoint`` (the default, under the plain keys), ``forward`` (forward-mode
    tangents, ``*_forward``) and ``autograd`` (``*_autograd``).
    """
    from controllers.dmps import PAPER_PRESET, DMPSConfig, DMPSModel, correct

    torch.set_num_threads(min(torch.get_num_threads(), 2) or 1)
    obs1, mask = _dense_observations(1)
    obs_b, _ = _dense_observations(batch)
    out: dict = {}
    sizes = {
        "latent_256": (PAPER_PRESET["latent_dim"], PAPER_PRESET["hidden_dim"], PAPER_PRESET["horizon"]),
        "shipped": shipped or shipped_dmps_size(),
    }
    for key, (latent, hidden, horizon) in sizes.items():
        torch.manual_seed(0)
        model = DMPSModel(DMPSConfig(obs_dim=obs1.shape[-1], latent_dim=latent, hidden_dim=hidden, horizon=horizon))
        a1 = torch.zeros(obs1.shape[:-1] + (2,))
        ab = torch.zeros(obs_b.shape[:-1] + (2,))
        for method in ("adjoint", "forward", "autograd"):
            for _ in range(20):
                correct(model, obs1, a1, mask, method=method)
            lat = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                correct(model, obs1, a1, mask, method=method)
                lat.append(time.perf_counter() - t0)
            for _ in range(3):
                correct(model, obs_b, ab, mask, method=method)
            thr = []
            for _ in range(batched_calls):
                t0 = time.perf_counter()
                correct(model, obs_b, ab, mask, method=method)
                thr.append(obs_b.shape[0] * obs_b.shape[1] / (time.perf_counter() - t0))
            rec = _percentiles(lat)
            rec["batched_agent_steps_per_s"] = statistics.median(thr)
            rec.update(
                {
                    "latent_dim": latent,
                    "hidden_dim": hidden,
                    "horizon": horizon,
                    "agents": obs1.shape[1],
                    "batch_scenes": batch,
                    "batched_calls": batched_calls,
                    "method": method,
                }
            )
            out[key if method == "adjoint" else f"{key}_{method}"] = rec
    out["settings"] = {"threads": torch.get_num_threads(), "torch": torch.__version__}
    return out


def _safety_states(n_scenes: int, warmup_steps: int, steps: int, first_seed: int = 2000, cfg: SimConfig | None = None):
    """Consecutive states of ``n_scenes`` dense scenes (seeds from ``first_seed``) under the
    scripted controller.

    Yields (env, obs, nominal_norm) at each of ``steps`` steps after ``warmup_steps``; the
    scripted action is the nominal one the safety layers filter.
    """
    from controllers.scripted import scripted_action
    from sim.spaces import normalize_action

    cfg = cfg or SimConfig()
    env = IntersectionEnv(cfg)
    obs = env.reset([generate("dense", first_seed + s) for s in range(n_scenes)])
    for t in range(warmup_steps + steps):
        phys = scripted_action(env.batch, env.state, cfg)
        if t >= warmup_steps:
            yield env, obs, normalize_action(phys, env.stepper.low, env.stepper.high).clamp(-1, 1)
        obs = env.step(phys).obs


def _dmps_model():
    """(model, description, sim config of its observations): the shipped DMPS model when there is
    one, else an untrained one of the shipped size (the latency does not depend on the weights)."""
    from controllers.dmps import DMPSConfig, DMPSModel
    from dmps_verify.checkpoint import CheckpointError
    from dmps_verify.policies import default_policy
    from sim.spaces import obs_dim

    try:
        pol = default_policy()
        return pol.agents.dmps, "shipped dmps checkpoint", pol.cfg
    except CheckpointError:
        cfg = SimConfig()
        torch.manual_seed(0)
        return (
            DMPSModel(DMPSConfig(obs_dim=obs_dim(cfg))),
            "untrained model of the shipped size (no shipped checkpoint)",
            cfg,
        )


def bench_safety(
    n_scenes: int = 2,
    steps: int = 12,
    nmpc_agents: int = 8,
    cvxpy_cases: int = 150,
    progress: Callable[[str], None] | None = None,
    nmpc_solvers: tuple[str, ...] = ("ipopt",),
) -> dict:
    """Per-decision latency of every safety layer on the same dense states, in one run.

    - ``dmps``: one agent's correction (the default dC/da, `controllers.dmps.cost_and_grad`, with the shipped H);
      ``dmps_scene`` corrects all 25 agents of a scene in one call.
    - ``cbf_osqp``: building the QP and solving it with the per-agent OSQP instance, warm-started
      from that agent's previous step (as in the closed-loop shield). The rows of a scene are built
      in one vectorised call (``CBFFilter.filter_scene``); a decision counts its share of that
      (``cbf_osqp_scene`` is the whole scene). ``cbf_osqp_solve`` is the solve alone. Decisions
      whose box-clipped nominal action already meets every row skip OSQP (exact; their share is
      ``settings.cbf_shortcut_share``): ``cbf_osqp_clip`` are those, ``cbf_osqp_qp`` the ones
      that call OSQP. ``cbf_cvxpy``: the same QPs through cvxpy (HiGHS).
    - ``nmpc_*``: ``nmpc_agents`` agents (half vehicles, half robots, those with the nearest
      neighbour) over the consecutive steps, obstacles at constant velocity. Cold: IPOPT from
      holding the nominal action. Warm: from the previous step's solution and multipliers, shifted.
      Multi-start: 6 starts (nominal, brake, DMPS, CBF, 2 random) plus the FCL re-check.
      ``nmpc_h10_no_swept_bound_warm`` repeats the warm H = 10 solves without ``NMPCConfig.swept_bound``.
      Every NMPC key also comes per class (``..._vehicle``, ``..._robot``). A vehicle's solves take several
      times a robot's and half the agents are of each class, so the pooled p50 falls where the two classes
      meet (for the cold solves, which do not overlap, midway between the slowest robot solve and the fastest
      vehicle one) and moves with those few solves rather than with either class.
    - ``nmpc_solvers``: the NMPC keys above are IPOPT's (``NMPCConfig.solver``); each further solver (``"fatrop"``)
      times the same solves under keys ending in its name, each agent's steps solved by one solver and then the
      next, and ``settings.nmpc_solver_agreement`` compares its cold H = 10 first actions with IPOPT's.
    """
    import numpy as np

    from controllers.cbf import CBFFilter, build_problem, solve_cvxpy
    from controllers.dmps import correct
    from controllers.nmpc import NMPCConfig, default_starts, problem_for, solve_multistart, solve_start
    from controllers.scene import scene_from_state

    torch.set_num_threads(1)
    say = progress or (lambda msg: None)
    model, model_source, sim_cfg = _dmps_model()
    states = list(_safety_states(n_scenes, 60, steps, cfg=sim_cfg))
    env0, obs0, _ = states[0]
    mask = (env0.stepper.high > env0.stepper.low).float()
    keys = (
        "dmps",
        "dmps_scene",
        "cbf_osqp",
        "cbf_osqp_solve",
        "cbf_osqp_qp",
        "cbf_osqp_clip",
        "cbf_osqp_scene",
        "cbf_cvxpy",
    )
    lat: dict[str, list[float]] = {k: [] for k in keys}
    filters = {b: CBFFilter() for b in range(n_scenes)}
    for f in filters.values():
        f.prepare(range(env0.state.status.shape[1]))  # OSQP is set up once per agent, before the run
    # Compile (or load from Numba's cache) the CBF kernels before timing: a one-off per process.
    CBFFilter().filter_scene(scene_from_state(env0.batch, env0.state, 0, env0.cfg), states[0][2][0].double().numpy())
    problems, scenes = [], []
    shortcut = 0
    say("dmps and cbf")
    for env, obs, nom in states:
        for b in range(n_scenes):
            scene = scene_from_state(env.batch, env.state, b, env.cfg)
            scenes.append((scene, nom[b].double().numpy()))
            t0 = time.perf_counter()
            correct(model, obs[b : b + 1], nom[b : b + 1], mask)
            lat["dmps_scene"].append(time.perf_counter() - t0)
            for i in np.nonzero(scene.active)[0]:
                i = int(i)
                t0 = time.perf_counter()
                correct(model, obs[b : b + 1, i : i + 1], nom[b : b + 1, i : i + 1], mask[i : i + 1])
                lat["dmps"].append(time.perf_counter() - t0)
            # The CBF rows of the whole scene are built in one vectorised call; a decision's time is
            # its share of that plus its own solve (filter_scene's build_ms + solve_ms).
            t0 = time.perf_counter()
            results = filters[b].filter_scene(scene, nom[b].double().numpy())
            scene_s = time.perf_counter() - t0
            lat["cbf_osqp_scene"].append(scene_s)
            for i, r in results.items():
                decision_s = (r.build_ms + r.solve_ms) * 1e-3
                lat["cbf_osqp"].append(decision_s)
                lat["cbf_osqp_solve"].append(r.solve_ms * 1e-3)
                lat["cbf_osqp_qp" if r.iterations else "cbf_osqp_clip"].append(decision_s)
                shortcut += r.iterations == 0
                if len(problems) < cvxpy_cases:
                    problems.append(build_problem(scene, i, nom[b, i].double().numpy()))
    say("cbf through cvxpy")
    solve_cvxpy(problems[0])  # first call imports and compiles the canonicalisation
    for p in problems:
        t0 = time.perf_counter()
        solve_cvxpy(p)
        lat["cbf_cvxpy"].append(time.perf_counter() - t0)

    # NMPC agents: those with the nearest neighbour at the first state, half of each class.
    first = scenes[:n_scenes]
    cands = []
    for b, (scene, _) in enumerate(first):
        for i in np.nonzero(scene.active)[0]:
            d = np.hypot(*(scene.pos_m[scene.active] - scene.pos_m[i]).T)
            d = np.sort(d)[1] if d.size > 1 else np.inf
            cands.append((d, b, int(i), bool(scene.is_vehicle[i])))
    cands.sort()
    chosen = [c for c in cands if c[3]][: nmpc_agents // 2] + [c for c in cands if not c[3]][: nmpc_agents // 2]
    extra: dict = {"nmpc_iterations": {}, "nmpc_feasible_share": {}}
    by_class: dict[str, tuple[list[float], list[bool]]] = {}  # NMPC key -> (times, is vehicle)
    first_actions: dict[str, list] = {}  # solver -> each cold H = 10 solve's (feasible, first action)

    def timed(key: str, seconds: float, is_vehicle: bool) -> None:
        times, classes = by_class.setdefault(key, ([], []))
        times.append(seconds)
        classes.append(is_vehicle)

    def suffix(solver: str) -> str:  # IPOPT's keys keep their names; another solver's end in its own
        return "" if solver == "ipopt" else f"_{solver}"

    # h10_no_swept_bound: the same solves with the sample distances of radii plus margin only (no
    # ``NMPCConfig.swept_bound``), so that the run itself gives the cost of that bound as a ratio.
    # Each further solver's keys end in its name; an agent's steps are solved by each solver in turn.
    for key, horizon, bound in (("h10", 10, True), ("h10_no_swept_bound", 10, False), ("h30", 30, True)):
        iters: dict[str, list[int]] = {}
        feas: dict[str, list[bool]] = {}
        for _, b, i, veh in chosen:
            for solver in nmpc_solvers:
                cfg = NMPCConfig(horizon=horizon, swept_bound=bound, solver=solver)
                sfx = suffix(solver)
                say(f"nmpc H={horizon} {solver} agent {b}/{i}")
                prev = None
                for k in range(len(states)):
                    scene, nom = scenes[k * n_scenes + b]
                    if not scene.active[i]:
                        break
                    p = problem_for(scene, i, nom[i], cfg)
                    if key == "h10":
                        rec, out = solve_start(p, p.nominal, cfg, "nominal")
                        timed(f"nmpc_{key}_cold{sfx}", rec.solve_ms * 1e-3, veh)
                        iters.setdefault(f"{key}_cold{sfx}", []).append(rec.iterations)
                        first_actions.setdefault(solver, []).append((rec.feasible, out["controls"][0]))
                    if prev is not None and prev[0].feasible:
                        rec, out = solve_start(p, p.nominal, cfg, "warm", warm_from=prev[1])
                        timed(f"nmpc_{key}_warm{sfx}", rec.solve_ms * 1e-3, veh)
                        iters.setdefault(f"{key}_warm{sfx}", []).append(rec.iterations)
                    else:
                        rec, out = solve_start(p, p.nominal, cfg, "nominal")
                    feas.setdefault(f"{key}{sfx}", []).append(rec.feasible)
                    prev = (rec, out)
        for name, its in iters.items():
            extra["nmpc_iterations"][f"{name}_median"] = float(np.median(its))
        for name, fs in feas.items():
            extra["nmpc_feasible_share"][name] = float(np.mean(fs))
    say("nmpc multi-start")
    cbf_start = CBFFilter()  # the CBF action as a start (not timed): one OSQP set-up for all
    cfg = NMPCConfig(horizon=10)
    for _, b, i, veh in chosen:
        for k in range(0, len(states), 3):
            scene, nom = scenes[k * n_scenes + b]
            if not scene.active[i]:
                break
            p = problem_for(scene, i, nom[i], cfg)
            cbf_a = cbf_start.filter(scene, i, nom[i]).action
            obs_k, nom_k = states[k][1], states[k][2]
            d_a = correct(model, obs_k[b : b + 1, i : i + 1], nom_k[b : b + 1, i : i + 1], mask[i : i + 1])
            starts = default_starts(p, cfg, {"dmps": d_a.corrected[0, 0].double().numpy(), "cbf": cbf_a})
            for solver in nmpc_solvers:
                t0 = time.perf_counter()
                solve_multistart(p, dataclasses.replace(cfg, solver=solver), starts)
                timed(f"nmpc_multistart{suffix(solver)}", time.perf_counter() - t0, veh)
    for key, (times, _) in by_class.items():
        lat[key] = times
    if len(nmpc_solvers) > 1:
        # The solvers' cold H = 10 first actions, solve by solve, where both found a feasible solution.
        ref = first_actions[nmpc_solvers[0]]
        for solver in nmpc_solvers[1:]:
            both = [(a, b) for (fa, a), (fb, b) in zip(ref, first_actions[solver], strict=True) if fa and fb]
            extra.setdefault("nmpc_solver_agreement", {})[solver] = {
                "solves": len(ref),
                "both_feasible": len(both),
                "feasible_differs": sum(fa != fb for (fa, _), (fb, _) in zip(ref, first_actions[solver], strict=True)),
                "max_first_action_diff": max((float(np.abs(a - b).max()) for a, b in both), default=None),
            }
    # per class as well (docstring: the pooled median lies where the classes meet)
    for key, (times, veh) in by_class.items():
        for name, want in (("vehicle", True), ("robot", False)):
            lat[f"{key}_{name}"] = [t for t, v in zip(times, veh, strict=True) if v == want]
    out = {k: _percentiles(v) for k, v in lat.items() if v}
    out["settings"] = {
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "states": f"{n_scenes} dense scenes (seeds 2000..), {steps} consecutive steps from t = 6 s, scripted nominal",
        "dmps_model": model_source,
        "cbf_shortcut_share": shortcut / max(len(lat["cbf_osqp"]), 1),
        # OSQP solves of the timed decisions, those run again (out of iterations, or unpolished), and those
        # OSQP did not converge on that went to the interior-point fallback (Clarabel)
        **{
            f"cbf_osqp_{name}": sum(
                getattr(f.solver(slot, relaxed), f"n_{name}")
                for f in filters.values()
                for slot in range(env0.state.status.shape[1])
                for relaxed in (False, True)
            )
            for name in ("solves", "retries", "fallbacks")
        },
        "nmpc_agents": [
            {"scene": b, "agent": i, "vehicle": v, "nearest_m": round(float(d), 2)} for d, b, i, v in chosen
        ],
        **extra,
    }
    return out


# --- bench train: the trainer's throughput, and the time a shipped recipe needs for its budget


def stage_rates_from_history(history: list[dict]) -> dict[str, float]:
    """Median agent-steps/s of a run's own iterations, per curriculum density, from its history rows
    (``wall_s`` is cumulative; the first row of each density, which may carry a compilation, is left out)."""
    by_density: dict[str, list[float]] = {}
    for prev, row in zip(history, history[1:], strict=False):
        if prev.get("density") == row.get("density"):
            dt = row["wall_s"] - prev["wall_s"]
            if dt > 0:
                by_density.setdefault(row["density"], []).append((row["agent_steps"] - prev["agent_steps"]) / dt)
    return {d: statistics.median(r) for d, r in by_density.items()}


def projected_minutes(stages: list[tuple[str, float]], steps: int, rates: dict[str, float]) -> float:
    """Minutes of training iterations for ``steps`` agent-steps through the curriculum ``stages``
    (``(density, end fraction)``, as ``train.curriculum_stages``) at ``rates`` agent-steps/s per density."""
    start, total = 0.0, 0.0
    for density, end in stages:
        total += (end - start) * steps / rates[density]
        start = end
    return total / 60


def shipped_trainer(variant: str, models_root, out_dir) -> tuple:
    """``(trainer, stages, seed folder)``: a ``Trainer`` with the recorded settings and weights of the variant's
    first shipped seed, writing to ``out_dir``, its curriculum stages, and the seed's folder."""
    import dataclasses

    from dmps_verify.policies import load_policy, shipped_seeds
    from dmps_verify.train import Trainer, curriculum_stages

    seeds = shipped_seeds(variant, models_root)
    if not seeds:
        raise FileNotFoundError(f"no shipped {variant} checkpoint under {models_root / variant}")
    policy = load_policy(seeds[0])
    tr = Trainer(dataclasses.replace(policy.args, out=str(out_dir)))
    tr.agents.load_state_dict(policy.agents.state_dict())
    return tr, curriculum_stages(tr.args.curriculum, tr.args.density), seeds[0]


def place_in_stage(tr, stages: list[tuple[str, float]], index: int) -> None:
    """Puts the trainer's budget in the middle of curriculum stage ``index`` and restarts every scene."""
    density, end = stages[index]
    start = stages[index - 1][1] if index > 0 else 0.0
    tr.agent_steps = int((start + end) / 2 * tr.args.steps)
    if tr.density_now() != density:
        raise RuntimeError(f"{tr.args.variant}: stage {density} not reached at {tr.agent_steps} agent-steps")
    tr.reset_all()


def staggered_warmup(tr, warmup: int, done: Callable[[int, float], None] | None = None) -> None:
    """``warmup`` untimed training iterations; before iteration j > 0, every scene i with i mod ``warmup`` = j
    restarts, so that the scenes are at every point of their episodes afterwards (``bench_train``).
    ``done(j, seconds)`` is called after each."""
    for i in range(warmup):
        if i > 0:
            for j in range(i, tr.args.num_envs, warmup):
                tr.obs = tr.restart_scene(j)
        t0 = time.perf_counter()
        tr.update(tr.rollout())
        if done:
            done(i, time.perf_counter() - t0)


def _say_iteration(say: Callable[[str], None], label: str, total: int, i: int, seconds: float) -> None:
    say(f"{label}: iteration {i + 1}/{total} {seconds:.1f} s")


def bench_train(
    variants: list[str],
    iterations: int = 4,
    warmup: int = 7,
    models_root=None,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Training iterations (rollout and update) of each variant's shipped recipe, timed per density.

    For each variant the trainer is built from the recorded settings of its first shipped seed and
    starts from that seed's weights, so the scenes play out as they do late in a run (trained agents
    drive, stop and finish). For each curriculum density the
    budget is placed in the middle of its stage; ``warmup`` iterations are run untimed, then
    ``iterations`` timed. Scenes that all start together make an iteration's cost follow their
    episodes (the busiest in mid-episode: 10 to 19 s an iteration for AM-MAPPO), where a long run's
    scenes are at every point of theirs. So the warm-up staggers them: before its iteration j, every
    scene i with i mod ``warmup`` = j restarts. The default seven iterations of 6.4 s spread the starts
    over a 45 s episode. The median iteration gives agent-steps/s, and ``projected_min`` the
    minutes of iterations the recipe's whole budget takes at those rates (checkpoint writes not
    counted; they take well under a second each). The seed's own log gives ``as_trained`` rates,
    under whatever else ran on the machine then.

    The light stage is timed with the trained weights, not the early policy that trains there. Paired
    against a fresh run's first iterations (``scripts/fresh_vs_bench.py``) the fresh ones took 0.95 of
    these for vanilla MAPPO, 1.04 for DMPS-MAPPO and 1.07-1.13 for dmps-no-grad, whose fresh run kept
    about 345 agents on the road against the trained weights' 175-223 (docs/BENCHMARKS.md). So the light
    rate can err either way."""
    import tempfile

    from dmps_verify.policies import MODELS_DIR

    root = MODELS_DIR if models_root is None else models_root
    say = progress or (lambda msg: None)
    out: dict = {}
    for variant in variants:
        with tempfile.TemporaryDirectory() as tmp:
            tr, stages, seed = shipped_trainer(variant, root, tmp)
            args = tr.args
            rates, per_iter = {}, {}
            for index, (density, _) in enumerate(stages):
                place_in_stage(tr, stages, index)
                said = functools.partial(_say_iteration, say, f"{variant} {density}", warmup + iterations)
                staggered_warmup(tr, warmup, said)
                times = []
                for i in range(warmup, warmup + iterations):
                    t0 = time.perf_counter()
                    before = tr.agent_steps
                    tr.update(tr.rollout())
                    times.append(time.perf_counter() - t0)
                    said(i, times[-1])
                step = tr.agent_steps - before
                per_iter[density] = statistics.median(times)
                rates[density] = step / per_iter[density]
        history = json.loads((seed / "final.json").read_text())["info"]["history"]
        as_trained = stage_rates_from_history(history)
        out[variant] = {
            "seed": seed.name,
            "steps": args.steps,
            "num_envs": args.num_envs,
            "stages": [list(s) for s in stages],
            "iteration_s": per_iter,
            "agent_steps_per_s": rates,
            "projected_min": projected_minutes(stages, args.steps, rates),
            "as_trained_agent_steps_per_s": as_trained,
            "as_trained_projected_min": (
                projected_minutes(stages, args.steps, as_trained) if all(d in as_trained for d, _ in stages) else None
            ),
        }
    out["settings"] = {
        "iterations": iterations,
        "warmup": warmup,
        "torch_threads": torch.get_num_threads(),
        "machine": cpu_model(),
    }
    return out


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` where there is one), and the cores torch sees."""
    name = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} logical CPUs"
