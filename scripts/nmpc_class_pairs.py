"""The cold and warm H = 10 NMPC solves of `dmps-verify bench safety` (its states, agents and loop), each solve with
its agent's class, for comparing two trees per class: run it with PYTHONPATH set to each checkout in turn.

Usage:
  ``OMP_NUM_THREADS=1 PYTHONPATH=TREE python scripts/nmpc_class_pairs.py OUT.json``: one run, a row per state
  (agent, class, obstacle discs, cold and warm solve ms and IPOPT iterations);
  ``python scripts/nmpc_class_pairs.py --compare OLD.json NEW.json [OLD.json NEW.json ...]``: per pair, the
  median solve time of each class and of both pooled, and the gap between the classes (slowest robot solve,
  fastest vehicle solve).

Like ``scripts/nmpc_warm_pairs.py`` (whose agent choice it shares) it repeats the bench's loop instead of calling a
helper, so that it runs under older trees (d249531 in docs/BENCHMARKS.md).
"""

from __future__ import annotations

import json
import sys

import numpy as np


def run(path: str) -> None:
    import torch
    from nmpc_warm_pairs import bench_agents  # scripts/ is on the path when this file runs

    from controllers.nmpc import NMPCConfig, problem_for, solve_start
    from controllers.scene import scene_from_state
    from dmps_verify import bench

    torch.set_num_threads(1)
    _, _, sim_cfg = bench._dmps_model()
    n_scenes = 2
    states = list(bench._safety_states(n_scenes, 60, 20, cfg=sim_cfg))
    scenes = [
        (scene_from_state(env.batch, env.state, b, env.cfg), nom[b].double().numpy())
        for env, _, nom in states
        for b in range(n_scenes)
    ]
    chosen = bench_agents(scenes, n_scenes)
    cfg = NMPCConfig(horizon=10)
    rows = []
    for _, b, i, veh in chosen:
        prev = None
        for k in range(len(states)):
            scene, nom = scenes[k * n_scenes + b]
            if not scene.active[i]:
                break
            p = problem_for(scene, i, nom[i], cfg)
            rec, _ = solve_start(p, p.nominal, cfg, "nominal")
            row = {"vehicle": veh, "scene": b, "agent": i, "step": k, "discs": int(p.obstacles_r.size)}
            row.update(cold_ms=rec.solve_ms, cold_iterations=rec.iterations)
            if prev is not None and prev[0].feasible:
                rec, out = solve_start(p, p.nominal, cfg, "warm", warm_from=prev[1])
                row.update(warm_ms=rec.solve_ms, warm_iterations=rec.iterations)
            else:
                rec, out = solve_start(p, p.nominal, cfg, "nominal")
            prev = (rec, out)
            rows.append(row)
    with open(path, "w") as fh:
        json.dump(rows, fh)


CLASSES = (("pooled", lambda r: True), ("vehicle", lambda r: r["vehicle"]), ("robot", lambda r: not r["vehicle"]))


def compare(paths: list[str]) -> None:
    if len(paths) % 2:
        raise SystemExit("--compare takes OLD NEW pairs")
    for old_path, new_path in zip(paths[::2], paths[1::2], strict=True):
        old, new = (json.load(open(p)) for p in (old_path, new_path))
        if [(r["scene"], r["agent"], r["step"]) for r in old] != [(r["scene"], r["agent"], r["step"]) for r in new]:
            raise SystemExit(f"{old_path} and {new_path} time different states")
        print(f"{old_path} -> {new_path}")
        for kind in ("cold", "warm"):
            parts = []
            for name, keep in CLASSES:
                a = [r[f"{kind}_ms"] for r in old if keep(r) and f"{kind}_ms" in r]
                b = [r[f"{kind}_ms"] for r in new if keep(r) and f"{kind}_ms" in r]
                parts.append(f"{name} {np.median(a):.1f} -> {np.median(b):.1f} ({np.median(b) / np.median(a):.2f})")
            gaps = []
            for rows in (old, new):
                rob = [r[f"{kind}_ms"] for r in rows if not r["vehicle"] and f"{kind}_ms" in r]
                veh = [r[f"{kind}_ms"] for r in rows if r["vehicle"] and f"{kind}_ms" in r]
                gaps.append(f"{max(rob):.1f} | {min(veh):.1f}")
            print(f"  {kind} p50 ms: " + "; ".join(parts) + f"; slowest robot | fastest vehicle: {' -> '.join(gaps)}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--compare"]:
        compare(sys.argv[2:])
    else:
        run(sys.argv[1])
