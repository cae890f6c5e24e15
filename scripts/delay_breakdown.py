"""Where the delay comes from: the DESIGN.md delay (over finished agents) split by class, the delay the time-outs
had built up by the limit, and paired comparisons on the agents two variants both bring home.

    .venv/bin/python scripts/delay_breakdown.py [--variants am,dmps,vanilla,rs] [--episodes 200]
        [--out docs/results/delay] [--against am]

Every shipped seed of each variant runs the evaluation scenarios of ``dmps-verify evaluate`` (first seed
10,000,000), deterministic policy. Each seed's per-agent outcomes are kept under ``--out`` as safetensors beside
a JSON key (checkpoint sha256, code fingerprint, episodes), so a stopped run resumes and a second process can
take other variants. Every variant sees the same scenarios, so agent k of one run is agent k of every other:
that is what the paired rows use (skipped when ``--against`` is not among ``--variants``). A seed run here has
its overall delay compared with its cached ``eval_dense_N.json``, where there is one, and a difference is printed.
Agents that collide or leave the road count in no delay. A diagnostic for docs/RESULTS.md: the delay the tables
report is not changed by it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from dmps_verify.evaluate import EVAL_SEED0, code_fingerprint
from dmps_verify.policies import load_policy, shipped_seeds
from dmps_verify.simulate import run_episodes, scenarios_for
from sim.env import IntersectionEnv
from sim.state import EMPTY

FIELDS = ("episode", "is_vehicle", "spawned", "finished", "collided", "offroad", "delay_s", "due_s")
"""Per agent. ``due_s`` is the scheduled spawn time plus the free-flow time: a finished agent's delay is its end
time minus ``due_s``, and a timed-out agent had built up ``limit - due_s`` of delay by the limit."""


def due_times(scenarios, cfg, batch_size: int) -> np.ndarray:
    """Scheduled spawn time + free-flow time of every agent, in the order ``run_episodes`` lists its outcomes
    (batch by batch, each (episode, slot) row-major over the slots a scenario uses)."""
    n_v = max(len(s.vehicles) for s in scenarios)
    n_r = max(len(s.robots) for s in scenarios)
    out = []
    for start in range(0, len(scenarios), batch_size):
        env = IntersectionEnv(cfg, n_v, n_r)
        env.reset(scenarios[start : start + batch_size])
        due = (env.batch.spawn_t_s + env.batch.free_flow_s).to(torch.float64)
        out.append(due[env.state.status != EMPTY].numpy())
    return np.concatenate(out)


def check_alignment(arrays: dict, cfg) -> None:
    """A finished agent's end time (delay + due) is a whole number of steps within the limit; due times listed in
    another order than the outcomes break that, and this raises."""
    if len(arrays["due_s"]) != len(arrays["episode"]):
        raise RuntimeError(f"{len(arrays['due_s'])} due times for {len(arrays['episode'])} agents")
    fin = arrays["finished"].astype(bool)
    steps = (arrays["delay_s"][fin] + arrays["due_s"][fin]) / cfg.dt_s
    off = float(np.abs(steps - np.round(steps)).max(initial=0.0))
    if off > 1e-4 or steps.max(initial=0.0) > cfg.max_steps + 1e-4:
        raise RuntimeError(f"due times do not line up with the outcomes (off by up to {off:.2g} steps)")


def agent_outcomes(scenarios, controller, cfg, batch_size: int = 64) -> tuple[dict, dict]:
    """Runs ``scenarios`` under ``controller``; returns ``(FIELDS -> per-agent array, the run's metrics)``."""
    with torch.no_grad():
        res = run_episodes(scenarios, controller, cfg, batch_size=batch_size)
    arrays = {name: np.ascontiguousarray(getattr(res.outcomes, name)) for name in FIELDS if name != "due_s"}
    arrays["due_s"] = due_times(scenarios, cfg, batch_size)
    check_alignment(arrays, cfg)
    return arrays, res.metrics


def seed_outcomes(folder: Path, scenarios, out: Path, code: str) -> dict:
    """``FIELDS -> array`` for one shipped seed: from ``out`` when its key matches, else run and stored."""
    episodes = len(scenarios)
    final = json.loads((folder / "final.json").read_text())
    key = {"checkpoint_sha256": final["sha256"], "code_sha256": code, "episodes": episodes, "first_seed": EVAL_SEED0}
    stem = out / f"{folder.parent.name}_{folder.name}"
    if stem.with_suffix(".json").exists() and json.loads(stem.with_suffix(".json").read_text()) == key:
        return load_file(stem.with_suffix(".safetensors"))
    policy = load_policy(folder)
    arrays, metrics = agent_outcomes(scenarios, policy, policy.cfg)
    save_file(arrays, str(stem.with_suffix(".safetensors")))
    stem.with_suffix(".json").write_text(json.dumps(key, indent=1) + "\n")
    cached = folder / f"eval_dense_{episodes}.json"
    if cached.exists():
        want = json.loads(cached.read_text())["metrics"]["avg_delay_s"]["value"]
        got = metrics["avg_delay_s"]["value"]
        if abs(want - got) > 1e-9:
            print(f"  note: {folder} delay {got:.6f} s here, {want:.6f} s in {cached.name}")
    return arrays


def seed_row(a: dict, limit_s: float) -> dict:
    """One seed's figures: percent of the spawned agents (of a class, where named), delays in s. A time-out is a
    spawned agent still driving at the limit; "with time-outs" counts each at the delay it had built by then.
    Agents that collided or left the road are in no delay."""
    spawned = a["spawned"].astype(bool)
    fin = a["finished"].astype(bool)
    veh = a["is_vehicle"].astype(bool)
    timeout = spawned & ~fin & ~a["collided"].astype(bool) & ~a["offroad"].astype(bool)
    accrued = limit_s - a["due_s"]
    either = np.where(fin, a["delay_s"], accrued)

    def pct(k, n):
        return 100 * k.sum() / max(n.sum(), 1)

    def mean(x):
        return x.mean() if len(x) else float("nan")

    row = {
        "delay_s": mean(a["delay_s"][fin]),
        "vehicle_delay_s": mean(a["delay_s"][fin & veh]),
        "robot_delay_s": mean(a["delay_s"][fin & ~veh]),
        "vehicles_finished_pct": pct(fin & veh, spawned & veh),
        "robots_finished_pct": pct(fin & ~veh, spawned & ~veh),
        "finishers_vehicle_pct": pct(fin & veh, fin),
        "timeout_pct": pct(timeout, spawned),
        "vehicles_timeout_pct": pct(timeout & veh, spawned & veh),
        "robots_timeout_pct": pct(timeout & ~veh, spawned & ~veh),
        "timeout_accrued_s": mean(accrued[timeout]),
        "with_timeouts_s": mean(either[fin | timeout]),
        "vehicle_with_timeouts_s": mean(either[(fin | timeout) & veh]),
        "robot_with_timeouts_s": mean(either[(fin | timeout) & ~veh]),
    }
    return {k: float(v) for k, v in row.items()}


FINISHED_COLUMNS = {
    "delay_s": "delay s (DESIGN.md: finished agents)",
    "vehicle_delay_s": "vehicles' delay s",
    "robot_delay_s": "robots' delay s",
    "vehicles_finished_pct": "vehicles finished %",
    "robots_finished_pct": "robots finished %",
    "finishers_vehicle_pct": "vehicles among finishers %",
}
TIMEOUT_COLUMNS = {
    "timeout_pct": "time out %",
    "vehicles_timeout_pct": "vehicles time out %",
    "robots_timeout_pct": "robots time out %",
    "timeout_accrued_s": "time-outs' delay by the limit s",
    "with_timeouts_s": "delay with time-outs s",
    "vehicle_with_timeouts_s": "vehicles' delay with time-outs s",
    "robot_with_timeouts_s": "robots' delay with time-outs s",
}


def table(rows: dict[str, list[dict]], columns: dict[str, str]) -> list[str]:
    """Markdown rows: each variant's mean +- std over its seeds, one column per key of ``columns``."""
    lines = ["| variant | seeds | " + " | ".join(columns.values()) + " |", "|---|---|" + "---|" * len(columns)]
    for v, rs in rows.items():
        lines.append(f"| {v} | {len(rs)} | " + " | ".join(mean_std([r[k] for r in rs]) for k in columns) + " |")
    return lines


def paired(a: dict, b: dict, vehicles: bool | None = None) -> tuple[float, int]:
    """Mean of (delay under ``a`` - delay under ``b``) over the agents both finish (only the vehicles, or only the
    robots, when ``vehicles`` is True or False), and how many they are."""
    if not (np.array_equal(a["episode"], b["episode"]) and np.array_equal(a["is_vehicle"], b["is_vehicle"])):
        raise RuntimeError("the two runs do not list the same agents; were they run on the same scenarios?")
    both = a["finished"].astype(bool) & b["finished"].astype(bool)
    if vehicles is not None:
        both &= a["is_vehicle"].astype(bool) == vehicles
    return (float((a["delay_s"][both] - b["delay_s"][both]).mean()) if both.any() else float("nan")), int(both.sum())


def mean_std(xs: list[float]) -> str:
    x = np.asarray(xs, dtype=float)
    return f"{x.mean():.2f} +- {x.std(ddof=1) if len(x) > 1 else 0.0:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="am,dmps,vanilla,rs")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--out", type=Path, default=Path("docs/results/delay"))
    parser.add_argument("--against", default="am", help="the variant the paired rows compare the others with")
    parser.add_argument("--run-only", action="store_true", help="fill the store for --variants and print nothing")
    opt = parser.parse_args()
    variants = [v.strip() for v in opt.variants.split(",") if v.strip()]
    opt.out.mkdir(parents=True, exist_ok=True)
    scenarios = scenarios_for("dense", opt.episodes, EVAL_SEED0)
    code = code_fingerprint()
    runs: dict[str, list[tuple[str, dict]]] = {}
    for v in variants:
        runs[v] = []
        for folder in shipped_seeds(v):
            print(f"{v} {folder.name}", flush=True)
            runs[v].append((folder.name, seed_outcomes(folder, scenarios, opt.out, code)))
    if opt.run_only:
        return
    limit_s = load_policy(shipped_seeds(variants[0])[0]).cfg.episode_limit_s
    rows = {v: [seed_row(a, limit_s) for _, a in seeds] for v, seeds in runs.items()}
    lines = [
        f"Dense, {opt.episodes} evaluation episodes per seed (first seed {EVAL_SEED0}), mean +- std over the shipped "
        "seeds. The agents that finish:",
        "",
        *table(rows, FINISHED_COLUMNS),
        "",
        f"The time-outs (spawned agents still driving at the {limit_s:g} s limit), and the delay when each counts at "
        "the delay it had built by the limit (a lower bound on what it would have had):",
        "",
        *table(rows, TIMEOUT_COLUMNS),
    ]
    report = {"episodes": opt.episodes, "first_seed": EVAL_SEED0, "limit_s": limit_s, "per_seed": {}, "paired": {}}
    for v, seeds in runs.items():
        report["per_seed"][v] = {name: row for (name, _), row in zip(seeds, rows[v], strict=True)}
    ref = opt.against
    if ref in runs:
        lines += [
            "",
            f"Paired on the same agents: {ref}'s delay minus the other's, over the agents both finish (seed k of "
            f"one against seed k of the other, in shipped order; mean +- std over the pairs, and the agents per "
            f"pair):",
            "",
            f"| {ref} against | pairs | all finishers s | agents | vehicles s | vehicles | robots s | robots |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for v, seeds in runs.items():
            if v == ref:
                continue
            cells, entry = [], {}
            for label, vehicles in (("all", None), ("vehicles", True), ("robots", False)):
                diffs, counts = [], []
                for (_, a), (_, b) in zip(runs[ref], seeds, strict=False):
                    d, c = paired(a, b, vehicles)
                    diffs.append(d)
                    counts.append(c)
                entry[label] = {"diff_s": diffs, "agents": counts}
                cells += [mean_std(diffs), f"{int(np.mean(counts))}"]
            report["paired"][v] = entry
            lines.append(f"| {v} | {len(entry['all']['diff_s'])} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    (opt.out / "delay_breakdown.md").write_text(text)
    (opt.out / "delay_breakdown.json").write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
