"""Times a fresh run's training iterations against those ``dmps-verify bench train`` times, in one process.

Two trainers of one recipe (the variant's first shipped seed's recorded settings) take turns, one iteration
each, so the VM's drift falls on both alike:

- **bench**: built as ``bench train`` builds it, with the shipped weights, the budget in the middle of the
  light stage and the scenes' starts staggered by the warm-up;
- **fresh**: built as ``dmps-verify train`` starts a new run, with initial weights and every scene started
  together at a budget of 0.

Prints each pair's seconds and active agents, then both medians and the median paired ratio (fresh over
bench). Neither trainer writes anything that outlives the process.

    OMP_NUM_THREADS=2 .venv/bin/python scripts/fresh_vs_bench.py dmps-no-grad --pairs 8
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time

import torch

from dmps_verify.bench import place_in_stage, shipped_trainer, staggered_warmup
from dmps_verify.policies import MODELS_DIR
from dmps_verify.train import Trainer


def timed_iteration(tr: Trainer) -> float:
    t0 = time.perf_counter()
    tr.update(tr.rollout())
    return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("variant")
    parser.add_argument("--pairs", type=int, default=8)
    parser.add_argument("--warmup", type=int, default=7, help="bench's staggered warm-up iterations")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as bench_dir, tempfile.TemporaryDirectory() as fresh_dir:
        bench, stages, _ = shipped_trainer(args.variant, MODELS_DIR, bench_dir)
        place_in_stage(bench, stages, 0)
        staggered_warmup(bench, args.warmup)
        fresh = Trainer(dataclasses.replace(bench.args, out=fresh_dir))
        fresh.reset_all()
        timed_iteration(fresh)  # its first iteration carries the compilation
        times: dict[str, list[float]] = {"bench": [], "fresh": []}
        for i in range(args.pairs):
            for name, tr in (("bench", bench), ("fresh", fresh)):
                times[name].append(timed_iteration(tr))
            active = {name: int(tr.env.state.active.sum()) for name, tr in (("bench", bench), ("fresh", fresh))}
            print(
                f"pair {i}: bench {times['bench'][-1]:.2f} s ({active['bench']} active), "
                f"fresh {times['fresh'][-1]:.2f} s ({active['fresh']} active)",
                flush=True,
            )
    ratios = [f / b for b, f in zip(times["bench"], times["fresh"], strict=True)]
    print(
        f"{args.variant}, {torch.get_num_threads()} threads, light stage: median bench "
        f"{statistics.median(times['bench']):.2f} s, fresh {statistics.median(times['fresh']):.2f} s, "
        f"median paired ratio fresh / bench {statistics.median(ratios):.3f} over {args.pairs} pairs"
    )


if __name__ == "__main__":
    main()
