"""IPOPT options on the vehicles' NMPC solves of `dmps-verify bench safety`: the bench's 80 cold H = 10 vehicle solves
(its states and agents), first with the project's options, then with each option set given, in one process.

Usage: ``OMP_NUM_THREADS=1 python scripts/nmpc_ipopt_options.py [--timing] [KEY=VALUE[,KEY=VALUE...] ...]``.
Each argument is one option set (comma-separated IPOPT options); each set is timed twice, after the baseline.
Prints per set the total and median solve time and the IPOPT iterations, and the return statuses other than
success. ``--timing`` prints IPOPT's own timing statistics of one 26-disc solve instead.
"""

from __future__ import annotations

import sys
from collections import Counter

import casadi as ca
import numpy as np
import torch
from nmpc_warm_pairs import bench_agents  # scripts/ is on the path when this file runs

from controllers import nmpc
from controllers.nmpc import NMPCConfig, problem_for, solve_start
from controllers.scene import scene_from_state
from dmps_verify import bench


def vehicle_problems(cfg: NMPCConfig) -> list:
    _, _, sim_cfg = bench._dmps_model()
    states = list(bench._safety_states(2, 60, 20, cfg=sim_cfg))
    scenes = [
        (scene_from_state(e.batch, e.state, b, e.cfg), nom[b].double().numpy())
        for e, _, nom in states
        for b in range(2)
    ]
    probs = []
    for _, b, i, veh in bench_agents(scenes, 2):
        for k in range(len(states)):
            scene, nom = scenes[k * 2 + b]
            if not scene.active[i]:
                break
            if veh:
                probs.append(problem_for(scene, i, nom[i], cfg))
    return probs


NLPSOL = ca.nlpsol


def with_options(extra: dict) -> None:
    """Every NLP built from now on gets ``extra`` (alone) on top of the project's IPOPT options."""

    def patched(name, plugin, nlp, opts):
        return NLPSOL(name, plugin, nlp, {**opts, "ipopt": {**opts["ipopt"], **extra}})

    nmpc.ca.nlpsol = patched
    nmpc._built.cache_clear()


def parse(arg: str) -> dict:
    out = {}
    for item in arg.split(","):
        key, value = item.split("=", 1)
        for kind in (int, float):
            try:
                value = kind(value)
                break
            except ValueError:
                pass
        out[key] = value
    return out


def time_all(probs: list, cfg: NMPCConfig, label: str) -> None:
    ms, iters, status = [], 0, Counter()
    for p in probs:
        rec, _ = solve_start(p, p.nominal, cfg, "nominal")
        ms.append(rec.solve_ms)
        iters += rec.iterations
        status[rec.status] += 1
    other = {k: v for k, v in status.items() if k != "Solve_Succeeded"}
    print(f"{label}: total {sum(ms):.0f} ms, median {np.median(ms):.1f} ms, iterations {iters}, other statuses {other}")


def main() -> None:
    torch.set_num_threads(1)
    cfg = NMPCConfig(horizon=10)
    probs = vehicle_problems(cfg)
    print(f"{len(probs)} vehicle problems, obstacle discs {sorted({p.obstacles_r.size for p in probs})}")
    args = sys.argv[1:]
    if "--timing" in args:
        with_options({"print_timing_statistics": "yes", "print_level": 3})
        p = [q for q in probs if q.obstacles_r.size == 26][5]
        rec, _ = solve_start(p, p.nominal, cfg, "nominal")
        print(f"solve {rec.solve_ms:.1f} ms, {rec.iterations} iterations")
        return
    for rep in (1, 2):
        time_all(probs, cfg, f"project options, run {rep}")
    for arg in args:
        with_options(parse(arg))
        for rep in (1, 2):
            time_all(probs, cfg, f"{arg}, run {rep}")


if __name__ == "__main__":
    main()
