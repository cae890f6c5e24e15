"""In one process, a campaign's batched rollout under an older ``falsification/rollout.py`` against today's.

Usage: ``git show REV:falsification/rollout.py > /tmp/rollout_old.py`` then
``python scripts/rollout_ab.py /tmp/rollout_old.py [threads] [pairs]``. Both run on today's simulator and the
shipped DMPS-MAPPO over the same 16 dense episodes (the first uniform points of ``bench falsify``), alternating
old then new in each pair, so that a noisy machine's phases touch both alike. It first checks that the two give
the same traces and robustness minima, then prints each pair and the median of the new/old time ratios.
"""

from __future__ import annotations

import importlib.util
import statistics
import sys
import time

import torch

import falsification.rollout as new
from dmps_verify.falsify import bench_scenarios, choose_controller
from sim.scenario import generate


def main() -> None:
    path = sys.argv[1]
    torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)
    pairs = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    spec = importlib.util.spec_from_file_location("rollout_old", path)
    old = importlib.util.module_from_spec(spec)
    sys.modules["rollout_old"] = old  # its dataclasses look their module up
    spec.loader.exec_module(old)
    choice = choose_controller("policy", None)
    base = generate("dense", 0)
    args = (bench_scenarios(base, choice.cfg, 16), choice.controller, choice.cfg, len(base.vehicles), len(base.robots))
    for a, b in zip(old.rollout(*args), new.rollout(*args), strict=True):  # also the warm-up
        same = (a.robustness_m, a.vr_robustness_m, a.weighted) == (b.robustness_m, b.vr_robustness_m, b.weighted)
        if a.trace_sha256() != b.trace_sha256() or not same:
            raise SystemExit("the two rollouts differ")
    t_old, t_new = [], []
    for k in range(pairs):
        t0 = time.perf_counter()
        old.rollout(*args)
        t1 = time.perf_counter()
        new.rollout(*args)
        t2 = time.perf_counter()
        t_old.append(t1 - t0)
        t_new.append(t2 - t1)
        r = t_new[-1] / t_old[-1]
        print(f"pair {k}: old {t_old[-1]:.2f} s, new {t_new[-1]:.2f} s, new/old {r:.3f}", flush=True)
    ratio = statistics.median(n / o for n, o in zip(t_new, t_old, strict=True))
    med_old, med_new = statistics.median(t_old), statistics.median(t_new)
    print(f"median old {med_old:.2f} s, new {med_new:.2f} s, median ratio {ratio:.3f}")


if __name__ == "__main__":
    main()
