"""The failed-run rule, stated before the 25M matrix was trained (docs/RESULTS.md, twenty-fourth session): a
training run fails when the training success of its vehicles or of its robots, averaged over its last
ITERATIONS iterations (default 20, about 2M agent-steps at 64 scenes), is under FLOOR percent (default 10).
Each variant ships its first three seeds that do not fail; a failed run is reported, never dropped silently.

    .venv/bin/python scripts/failed_runs.py RUN_DIR [RUN_DIR ...] [--iterations 20] [--floor 10]

A run is read from its ``final.json`` (else ``latest.json``, marked as unfinished). Only the training log is
used: no evaluation or validation episode.
"""

import argparse
import json
import math
from pathlib import Path

from dmps_verify.train import class_success_means


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--floor", type=float, default=10.0)
    opt = parser.parse_args()
    for run in opt.runs:
        path = run / "final.json"
        if not path.exists():
            path = run / "latest.json"
        if not path.exists():
            print(f"{run}: no final.json or latest.json")
            continue
        info = json.loads(path.read_text())["info"]
        per_class = class_success_means(info["history"], opt.iterations)
        means = {"vehicles": per_class["v"], "robots": per_class["r"]}
        if all(math.isnan(m) for m in means.values()):
            print(f"{run}: no per-class training success in its log (a run from before the per-class counters)")
            continue
        failed = [k for k, m in means.items() if math.isnan(m) or m < opt.floor]
        done = (
            ""
            if path.name == "final.json"
            else f" (unfinished: {info['agent_steps'] / 1e6:.1f}M of {info['args']['steps'] / 1e6:.0f}M)"
        )
        verdict = f"FAILED ({', '.join(failed)} under {opt.floor:g}%)" if failed else "ok"
        shown = ", ".join(f"{k} {m:.1f}%" for k, m in means.items())
        print(f"{run}: {verdict}; last {opt.iterations} iterations: {shown}{done}")


if __name__ == "__main__":
    main()
