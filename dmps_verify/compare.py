"""DMPS's one-step correction against the CBF-QP and the MPC-optimal safe action (DESIGN.md section 8).

For one agent at one state of a recorded episode: the nominal action ``a_n`` (the policy's mean),
the DMPS action ``a_d``, the CBF action ``a_c`` and the MPC action ``a*`` (multi-start NMPC, H = 10,
the others on their recorded future: replayed ground truth; the cheapest feasible plan found, the safe
continuations after the other three and free solves from them included: ``controllers.nmpc.improve_with``),
all in normalised units. The nominal and DMPS actions are compared as the motion the simulator realises
from the current speed (``controllers.nmpc.realisable``: it clamps the speed, so braking while stopped is a
zero acceleration); ``actions_raw`` keeps the policy's outputs.

Divergence measures: ``||a_d - a*||``, ``||a_c - a*||``, the correction ratio
``||a_d - a_n|| / ||a* - a_n||``, the cosine between ``a_d - a_n`` and ``a* - a_n``, and the oracle
step: the smallest alpha along DMPS's own direction (``clip(a_n - alpha dC/da)``) whose action has a
safe continuation, against the alpha used. An action is safe when the NMPC with ``u_0`` fixed to it
finds a feasible continuation.

Classification of ``a_d``:
- ``safe and close``: safe, and it corrects no more than the MPC (ratio <= 1) or lies within
  ``CLOSE`` of ``a*``;
- ``over-corrected``: safe, farther than ``CLOSE`` from ``a*`` and correcting more than it;
- ``under-corrected``: not safe, and the correction points toward ``a*`` (cosine >= 0) or there
  was none to make;
- ``wrong direction``: not safe, and the correction points away from ``a*`` (cosine < 0);
- ``no safe action``: the multi-start NMPC finds no feasible solution (too late for any action).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from controllers.cbf import CBFFilter
from controllers.dmps import correct
from controllers.nmpc import (
    NMPCConfig,
    default_starts,
    improve_with,
    problem_for,
    realisable,
    safe_continuation,
    solve_multistart,
)
from controllers.scene import Scene, replay_prediction, scene_from_state
from falsification.campaign import counterexample_notes
from falsification.rollout import layout_batch, torch_threads, trace_digest
from sim.env import IntersectionEnv
from sim.scenario import Scenario
from sim.spaces import denormalize_action
from sim.state import on_map_of

CLOSE = 0.1
"""Normalised distance to ``a*`` under which a safe DMPS action counts as close."""


@dataclass
class Recording:
    """One episode under a policy, with what the comparison needs at every step."""

    scenes: list[Scene]
    obs: list[torch.Tensor]
    """(N, O) per step."""
    nominal: list[torch.Tensor]
    """(N, 2) normalised, as the safety layer receives it (``LoadedPolicy.executed_nominal``)."""
    poses: np.ndarray
    """(T, N, 3)."""
    on_map: np.ndarray
    """(T, N)."""
    low: torch.Tensor
    high: torch.Tensor
    cfg: object
    status: np.ndarray | None = None
    """(T, N) status codes (``sim.state``)."""

    def trace_sha256(self) -> str:
        """The digest ``falsification.rollout.EpisodeRecord.trace_sha256`` gives the same episode's trace: equal
        digests mean the states compared here are those of the campaign's rollout, bit for bit."""
        return trace_digest(self.poses, self.status)


def record_episode(scenario: Scenario, policy) -> Recording:
    """Runs one episode under ``policy`` (a ``LoadedPolicy``) and keeps every step."""
    return record_episodes([scenario], policy)[0]


def record_episodes(scenarios: list[Scenario], policy, keep: list[int] | None = None) -> list[Recording]:
    """Runs the episodes as one batch under ``policy`` and keeps every step of each, to its own end.

    The batch is laid out as a campaign's rollout lays out the same scenarios (``falsification.rollout``,
    slots for the most vehicles and robots of any of them), so each recording's trace is the rollout's bit for
    bit, where a batch of one may round the policy's matrix products differently. ``keep``: the rows to return
    (all by default); the others are simulated only."""
    cfg = policy.cfg
    n_v = max(len(s.vehicles) for s in scenarios)
    n_r = max(len(s.robots) for s in scenarios)
    env = IntersectionEnv(cfg, n_v, n_r)
    obs = env.reset(scenarios)
    rows = list(range(len(scenarios))) if keep is None else list(keep)
    scenes, obs_l, nom_l = ({b: [] for b in rows} for _ in range(3))
    poses, status, length = [], [], dict.fromkeys(rows, 0)
    while True:
        st = env.state
        nominal = policy.executed_nominal(env.batch, st, obs)
        done = env.done()
        for b in rows:
            if length[b]:
                continue
            scenes[b].append(scene_from_state(env.batch, st, b, cfg))
            obs_l[b].append(obs[b].clone())
            nom_l[b].append(nominal[b].clone())
            if bool(done[b]):
                length[b] = len(scenes[b])  # the first done pose, inclusive
        poses.append(torch.cat((st.pos_m[rows], st.heading_rad[rows, :, None]), -1).numpy().copy())
        status.append(st.status[rows].numpy().copy())
        if all(length.values()):
            break
        obs = env.step(policy(env.batch, st, obs)).obs
    poses_a, status_a = np.stack(poses, 1), np.stack(status, 1)  # (len(rows), T, N, ...)
    out = []
    for k, b in enumerate(rows):
        sb = status_a[k, : length[b]]
        out.append(
            Recording(
                scenes[b],
                obs_l[b],
                nom_l[b],
                poses_a[k, : length[b]],
                on_map_of(sb),
                env.stepper.low,
                env.stepper.high,
                cfg,
                sb,
            )
        )
    return out


def record_counterexample(scenario: Scenario, policy) -> tuple[Recording, dict | None]:
    """Records a scenario, at the batch layout and torch thread count its campaign simulated it at when it is
    a counterexample file (``notes.falsification``), so that its states are those of the trace FCL confirmed.

    Returns the recording and, for a counterexample, ``{"batch_size", "batch_row", "torch_threads",
    "identical"}``: whether the recorded trace equals the stored one bit for bit (it cannot under another
    controller or machine). Any other scenario is recorded alone, with None."""
    notes = counterexample_notes(scenario)
    if notes is None:
        return record_episode(scenario, policy), None
    size, row = int(notes["batch_size"]), int(notes["batch_row"])
    threads = int(notes.get("torch_threads", torch.get_num_threads()))
    with torch_threads(threads):
        rec = record_episodes(layout_batch(scenario, size, row), policy, keep=[row])[0]
    identical = rec.trace_sha256() == notes["trace_sha256"]
    return rec, {"batch_size": size, "batch_row": row, "torch_threads": threads, "identical": identical}


def _unit_dist(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)))


def _mpc_problem(rec: Recording, t: int, i: int, nominal: np.ndarray, cfg: NMPCConfig):
    """Agent i's NMPC problem against the others' recorded future (replayed ground truth)."""
    scene = rec.scenes[t]
    others = np.array([j for j in np.nonzero(rec.on_map[t])[0] if j != i], dtype=int)
    pred = replay_prediction(rec.poses, rec.on_map, t, others, cfg.horizon, scene.half_extent_m)
    return problem_for(scene, i, nominal, cfg, pred)


def oracle_alpha(
    safe_at, grad: np.ndarray, used_alpha: float, nominal_safe: bool, grid: int = 24, used_safe: bool = False
) -> float | None:
    """The oracle step along DMPS's own direction (DESIGN.md section 8): the smallest alpha whose action
    ``safe_at(alpha)`` holds, 0 where the nominal is safe, None where no alpha up to a normalised move of 4 is.

    The scan takes ``grid`` alphas up to that move and six up to ``used_alpha``, so the alpha DMPS used is among
    them and a safe corrected action bounds the oracle by the alpha that made it; ``used_safe`` says it is safe
    without asking ``safe_at`` (a wider test found it so). Between the last unsafe and the first safe alpha it
    bisects 8 times. The verdicts along the ray need not form an interval (the multi-start NMPC can miss a
    continuation; safe sets are not convex), so this is the first safe alpha the scan meets."""
    if nominal_safe:
        return 0.0
    g_norm = float(np.linalg.norm(grad))
    if g_norm <= 1e-9:
        return None
    scan = np.linspace(0.0, 4.0 / g_norm, grid + 1)[1:]
    if used_alpha > 0:
        scan = np.union1d(scan, np.linspace(0.0, used_alpha, 7)[1:])
    prev = 0.0
    for al in scan:
        if (used_safe and al == used_alpha) or safe_at(float(al)):
            lo, hi = prev, float(al)
            for _ in range(8):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if safe_at(mid) else (mid, hi)
            return hi
        prev = float(al)
    return None


def compare_state(rec: Recording, policy, t: int, i: int, cfg: NMPCConfig = NMPCConfig(), alpha_grid: int = 24) -> dict:
    """Every action and divergence measure of DESIGN.md section 8 for agent i at step t."""
    scene = rec.scenes[t]
    if not scene.active[i]:
        raise ValueError(f"agent {i} is not active at step {t} (t = {t * rec.cfg.dt_s:.1f} s)")
    veh = bool(scene.is_vehicle[i])
    mask = policy.correction_mask(torch.as_tensor(veh), rec.low[i], rec.high[i])
    a_n_t = rec.nominal[t][i]
    res = correct(policy.agents.dmps, rec.obs[t][i][None], a_n_t[None], mask)
    a_n = a_n_t.double().numpy()
    a_d = res.corrected[0].double().numpy()
    grad = res.grad[0].double().numpy()
    used_alpha = float(res.alpha)
    cbf = CBFFilter().filter(scene, i, a_n)
    a_c = cbf.action
    p = _mpc_problem(rec, t, i, a_n, cfg)
    mpc = solve_multistart(p, cfg, default_starts(p, cfg, {"dmps": a_d, "cbf": a_c}))
    # Divergences compare the motions the simulator realises: it clamps the speed, so e.g. braking
    # while stopped is a zero acceleration (the CBF's bounds and the NMPC's constraints already
    # fold this in; the policy's raw outputs do not).
    a_n_raw, a_d_raw = a_n, a_d
    a_n, a_d = realisable(p, a_n_raw), realisable(p, a_d_raw)

    after = {
        k: safe_continuation(p, np.clip(u, -1, 1), cfg) for k, u in (("nominal", a_n), ("dmps", a_d), ("cbf", a_c))
    }
    # A safe continuation after one of these actions is a feasible plan of the free NLP too: where it costs less,
    # it (or the free solve started from it) is the better a*.
    mpc = improve_with(p, cfg, mpc, after)
    a_star = mpc.action if mpc.action is not None else np.full(2, np.nan)
    after["mpc"] = mpc
    safe_flags = {k: bool(r.feasible) for k, r in after.items()}
    second_pass = {k: True for k, r in after.items() if r.extra.get("second_pass", False)}
    # The scan keeps the first pass only (the second would try up to 76 more at each unsafe alpha); a DMPS
    # action that only the second pass found safe still bounds the oracle.
    first_pass = replace(cfg, wide_search=False)
    oracle = oracle_alpha(
        lambda al: bool(safe_continuation(p, np.clip(a_n - al * grad, -1, 1), first_pass).feasible),
        grad,
        used_alpha,
        safe_flags["nominal"],
        alpha_grid,
        used_safe=safe_flags["dmps"],
    )
    d_move, s_move = a_d - a_n, a_star - a_n
    dn, sn = float(np.linalg.norm(d_move)), float(np.linalg.norm(s_move))
    ratio = dn / sn if sn > 1e-6 else (0.0 if dn <= 1e-6 else None)  # None: a* = a_n, DMPS moved
    cosine = float(d_move @ s_move / (dn * sn)) if dn > 1e-6 and sn > 1e-6 else None
    dist_d = _unit_dist(a_d, a_star)
    if not mpc.feasible:
        cls = "no safe action"  # the NMPC finds no safe continuation from any first action tried
    elif safe_flags["dmps"]:
        cls = "safe and close" if (ratio is None or ratio <= 1.0 or dist_d <= CLOSE) else "over-corrected"
    else:
        cls = "wrong direction" if (cosine is not None and cosine < 0) else "under-corrected"
    low, high = rec.low[i], rec.high[i]

    def phys(u):
        if np.any(~np.isfinite(u)):
            return [None, None]
        return denormalize_action(torch.as_tensor(u, dtype=torch.float64), low.double(), high.double()).tolist()

    return {
        "t_s": t * rec.cfg.dt_s,
        "step": t,
        "agent": i,
        "kind": "vehicle" if veh else "robot",
        "actions": {"nominal": phys(a_n), "dmps": phys(a_d), "cbf": phys(a_c), "mpc": phys(a_star)},
        "actions_raw": {"nominal": phys(a_n_raw), "dmps": phys(a_d_raw)},
        "actions_normalised": {
            "nominal": a_n.tolist(),
            "dmps": a_d.tolist(),
            "cbf": a_c.tolist(),
            "mpc": a_star.tolist(),
        },
        "safe": safe_flags,
        "second_pass": second_pass,
        "divergence": {
            "dmps_to_mpc": dist_d,
            "cbf_to_mpc": _unit_dist(a_c, a_star),
            "correction_ratio": ratio,
            "cosine": cosine,
            "oracle_alpha": oracle,
            "alpha": used_alpha,
            "classification": cls,
        },
        "dmps": {"cost": float(res.cost[0]), "grad": grad.tolist(), "step_costs": res.step_costs[0].tolist()},
        "mpc": {
            "status": "feasible" if mpc.feasible else "infeasible",
            "solver": cfg.solver,
            "wide_search": cfg.wide_search,
            "best_start": mpc.best_start,
            "improved_by": mpc.extra.get("improved_by"),
            "starts": [
                {"name": s.name, "status": s.status, "feasible": s.feasible, "objective": s.objective}
                for s in mpc.starts
            ],
            "spread": mpc.spread,
            "solve_ms": mpc.solve_ms,
            "fcl_clean": mpc.fcl_clean,
            "obstacles": int(len(p.prediction.agents)),
            "prediction": p.prediction.source,
        },
        "cbf": {"status": cbf.status, "slack": cbf.slack, "solve_ms": cbf.solve_ms, "active": list(cbf.active)},
    }


def safe_set_map(rec: Recording, t: int, i: int, cfg: NMPCConfig = NMPCConfig(), n: int = 21) -> dict:
    """Fixed-u0 NMPC verdict over a grid of first actions (n x n for vehicles, 2n - 1 for robots)."""
    scene = rec.scenes[t]
    veh = bool(scene.is_vehicle[i])
    p = _mpc_problem(rec, t, i, rec.nominal[t][i].double().numpy(), cfg)
    acc = np.linspace(-1, 1, n if veh else 2 * n - 1)
    steer = np.linspace(-1, 1, n) if veh else np.zeros(1)
    safe = np.zeros((len(steer), len(acc)), bool)
    for r, d in enumerate(steer):
        for c, a in enumerate(acc):
            safe[r, c] = safe_continuation(p, np.array([a, d]), cfg).feasible
    return {"accel": acc, "steer": steer, "safe": safe, "vehicle": veh}


def plot_safe_set(grid: dict, result: dict, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    acts = result["actions_normalised"]
    marks = {"nominal": ("o", "black"), "dmps": ("*", "tab:red"), "cbf": ("s", "tab:blue"), "mpc": ("D", "tab:green")}
    fig, ax = plt.subplots(figsize=(5.5, 4.8) if grid["vehicle"] else (6.5, 2.2))
    if grid["vehicle"]:
        ax.pcolormesh(grid["accel"], grid["steer"], grid["safe"], cmap="RdYlGn", vmin=0, vmax=1, shading="nearest")
        for name, (m, col) in marks.items():
            u = acts[name]
            if u[0] is not None and np.all(np.isfinite(u)):
                ax.plot(u[0], u[1], m, color=col, ms=11, mec="white", label=name)
        ax.set_ylabel("steering (normalised)")
    else:
        ax.pcolormesh(grid["accel"], [0, 1], np.repeat(grid["safe"], 2, 0), cmap="RdYlGn", vmin=0, vmax=1)
        for k, (name, (m, col)) in enumerate(marks.items()):
            u = acts[name]
            if np.all(np.isfinite(u)):
                ax.plot(u[0], 0.2 + 0.2 * k, m, color=col, ms=11, mec="white", label=name)
        ax.set_yticks([])
    ax.set_xlabel("acceleration (normalised)")
    d = result["divergence"]
    ax.set_title(
        f"agent {result['agent']} ({result['kind']}) at t = {result['t_s']:.1f} s: {d['classification']}\n"
        f"green: a safe continuation exists (NMPC, u0 fixed)",
        fontsize=9,
    )
    ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def critical_states(rec: Recording, policy, correction_min: float = 0.05, ttc_s: float = 3.0) -> list:
    """(t, i) where DMPS corrects agent i by more than ``correction_min`` (normalised), or where i
    closes in on another agent: centres within 12 m (3 m between two robots), approaching at more
    than 0.1 m/s, and meeting within ``ttc_s`` at that rate. (Plain small separation is not
    enough: robots queued at a kerb stand within 2 m of each other and are trivially safe.)"""
    out = []
    if not rec.scenes:
        return out
    # A slot keeps its class over an episode, so one mask serves every step.
    mask = policy.correction_mask(torch.as_tensor(rec.scenes[0].is_vehicle), rec.low, rec.high)
    for t, scene in enumerate(rec.scenes):
        act = np.nonzero(scene.active)[0]
        if act.size == 0:
            continue
        res = correct(policy.agents.dmps, rec.obs[t][None], rec.nominal[t][None], mask)
        moved = (res.corrected[0] - rec.nominal[t]).norm(dim=-1).numpy()
        rel_p = scene.pos_m[None] - scene.pos_m[:, None]  # (N, N, 2): j relative to i
        rel_v = scene.velocity_mps[None] - scene.velocity_mps[:, None]
        dist = np.linalg.norm(rel_p, axis=-1)
        closing = -(rel_p * rel_v).sum(-1) / np.maximum(dist, 1e-6)
        robots = ~scene.is_vehicle
        near = np.where(robots[:, None] & robots[None, :], 3.0, 12.0)
        pair = (dist < near) & (closing > 0.1) & (dist / np.maximum(closing, 1e-6) < ttc_s)
        pair &= scene.active[None, :] & ~np.eye(scene.n, dtype=bool)
        for i in act:
            if moved[i] > correction_min or pair[i].any():
                out.append((t, int(i)))
    return out


def pre_collision_states(rec: Recording, lead_steps=(5, 10, 15)) -> list:
    """(t, i) at ``lead_steps`` steps before each collision of the episode, for both partners: the
    states where a safety layer had to act."""
    out = []
    hit = (rec.status == 3) & ~np.vstack((np.zeros((1, rec.status.shape[1]), bool), rec.status[:-1] == 3))
    for tc, i in zip(*np.nonzero(hit), strict=True):
        for k in lead_steps:
            t = int(tc) - k
            if t >= 0 and rec.scenes[t].active[i]:
                out.append((t, int(i)))
    return out


def pick_states(crit: list, pre: list, quota: int) -> list:
    """Up to ``quota`` states of one episode: up to half of them spread over the pre-collision states,
    the rest spread over the other critical states."""
    pick = [pre[k] for k in np.linspace(0, len(pre) - 1, min(quota // 2, len(pre))).astype(int)] if pre else []
    rest = [c for c in crit if c not in set(pick)]
    n_rest = min(quota - len(pick), len(rest))
    return pick + ([rest[k] for k in np.linspace(0, len(rest) - 1, n_rest).astype(int)] if n_rest else [])


def sweep(
    scenarios: list,
    labels: list[int],
    policy,
    max_states: int,
    progress=None,
    recordings: list | None = None,
    nmpc: NMPCConfig = NMPCConfig(),
) -> tuple[list[dict], list[dict]]:
    """The sweep rows over the critical states of each scenario's episode (``max_states`` in all, an
    equal quota per episode), and per episode the counts of states found and the digest of the trace they
    were found on (``Recording.trace_sha256``). ``labels`` name the episodes in the rows; ``progress`` is called
    with the number of rows so far. ``recordings``: the episodes already recorded (``record_episodes``);
    without them each is recorded alone. ``nmpc``: the NMPC's settings (``compare_state``)."""
    rows, found = [], []
    quota = max(1, -(-max_states // max(len(scenarios), 1)))
    for k, (label, scen) in enumerate(zip(labels, scenarios, strict=True)):
        rec = record_episode(scen, policy) if recordings is None else recordings[k]
        crit = critical_states(rec, policy)
        pre = pre_collision_states(rec)
        pre_set = set(pre)
        for t, i in pick_states(crit, pre, quota):
            if len(rows) >= max_states:
                break
            source = "pre-collision" if (t, i) in pre_set else "critical"
            rows.append(sweep_row(label, compare_state(rec, policy, t, i, nmpc), source))
            if progress:
                progress(len(rows))
        found.append({"critical": len(crit), "pre_collision": len(pre), "trace_sha256": rec.trace_sha256()})
    return rows, found


SWEEP_FIELDS = (
    "episode",
    "source",
    "t_s",
    "agent",
    "kind",
    "classification",
    "dmps_to_mpc",
    "cbf_to_mpc",
    "correction_ratio",
    "cosine",
    "oracle_alpha",
    "alpha",
    "safe_nominal",
    "safe_dmps",
    "safe_cbf",
    "safe_mpc",
    "mpc_spread",
    "mpc_solve_ms",
    "cbf_status",
    "second_pass",
    "mpc_improved_by",
    "trace_identical",
)
"""The sweep table's columns. ``second_pass``: the verdicts (of nominal, dmps, cbf, mpc, ";"-joined) that only
``NMPCConfig.wide_search``'s second pass found safe. ``mpc_improved_by``: the record (``improve_with``) that gave a
cheaper a* than every start of the free multi-start, empty where none did. ``trace_identical`` is filled in a
divergence campaign only (``dmps_verify.falsify.divergence_scorer``)."""


def sweep_row(episode: int, r: dict, source: str = "critical") -> dict:
    """One line of the sweep table; ``source`` is ``pre-collision`` or ``critical``."""
    d, s = r["divergence"], r["safe"]
    return {
        "episode": episode,
        "source": source,
        "t_s": round(r["t_s"], 2),
        "agent": r["agent"],
        "kind": r["kind"],
        "classification": d["classification"],
        "dmps_to_mpc": d["dmps_to_mpc"],
        "cbf_to_mpc": d["cbf_to_mpc"],
        "correction_ratio": d["correction_ratio"],
        "cosine": d["cosine"],
        "oracle_alpha": d["oracle_alpha"],
        "alpha": d["alpha"],
        "safe_nominal": s["nominal"],
        "safe_dmps": s["dmps"],
        "safe_cbf": s["cbf"],
        "safe_mpc": s["mpc"],
        "mpc_spread": r["mpc"]["spread"],
        "mpc_solve_ms": r["mpc"]["solve_ms"],
        "cbf_status": r["cbf"]["status"],
        "second_pass": ";".join(r.get("second_pass", {})),
        "mpc_improved_by": r["mpc"].get("improved_by") or "",
    }


def write_sweep(rows: list[dict], out: Path) -> dict:
    """The sweep table (CSV), summary plots, and a summary dict."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "sweep.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=SWEEP_FIELDS)
        w.writeheader()
        w.writerows(rows)
    feas = [r for r in rows if r["safe_mpc"]]
    classes = ("safe and close", "over-corrected", "under-corrected", "wrong direction")
    counts = {c: sum(r["classification"] == c for r in feas) for c in classes}
    dd = np.array([r["dmps_to_mpc"] for r in feas])
    dc = np.array([r["cbf_to_mpc"] for r in feas])
    pre = [r for r in feas if r["source"] == "pre-collision"]
    summary = {
        "states": len(rows),
        "pre_collision_states": sum(r["source"] == "pre-collision" for r in rows),
        "pre_collision_mpc_feasible": len(pre),
        "pre_collision_classification": {c: sum(r["classification"] == c for r in pre) for c in classes},
        "pre_collision_nominal_safe_share": float(np.mean([r["safe_nominal"] for r in pre])) if pre else None,
        "pre_collision_dmps_safe_share": float(np.mean([r["safe_dmps"] for r in pre])) if pre else None,
        "pre_collision_cbf_safe_share": float(np.mean([r["safe_cbf"] for r in pre])) if pre else None,
        "mpc_feasible": len(feas),
        "classification": counts,
        "median_dmps_to_mpc": float(np.median(dd)) if len(dd) else None,
        "median_cbf_to_mpc": float(np.median(dc)) if len(dc) else None,
        "dmps_safe_share": float(np.mean([r["safe_dmps"] for r in feas])) if feas else None,
        "cbf_safe_share": float(np.mean([r["safe_cbf"] for r in feas])) if feas else None,
        "nominal_safe_share": float(np.mean([r["safe_nominal"] for r in feas])) if feas else None,
        "second_pass_safe": {
            k: sum(k in str(r.get("second_pass", "")).split(";") for r in rows)
            for k in ("nominal", "dmps", "cbf", "mpc")
        },
        "mpc_improved": sum(bool(r.get("mpc_improved_by")) for r in rows),
    }
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    if len(dd):
        bins = np.linspace(0, max(dd.max(), dc.max(), 0.1), 25)
        axes[0].hist(dd, bins=bins, alpha=0.6, label=r"$\|a_d - a^*\|$ (DMPS)")
        axes[0].hist(dc, bins=bins, alpha=0.6, label=r"$\|a_c - a^*\|$ (CBF)")
        axes[0].set_xlabel("distance to the MPC-optimal action (normalised)")
        axes[0].legend(fontsize=8)
    axes[1].bar(range(len(classes)), [counts[c] for c in classes], color=["tab:green", "tab:orange", "tab:red", "k"])
    axes[1].set_xticks(range(len(classes)), classes, rotation=15, fontsize=8)
    axes[1].set_ylabel("critical states")
    fig.suptitle(f"DMPS vs MPC-optimal safe action on {len(feas)} critical states", fontsize=10)
    fig.tight_layout()
    fig.savefig(out / "sweep_summary.png", dpi=120)
    plt.close(fig)
    return summary
