"""Lists the runs of ``scripts/extend_seeds.sh`` as a markdown table for docs/RESULTS.md: each run's verdict
under the failed-run rule, its chosen iterate, the training loop's minutes to that iterate and to the run's end,
and the evaluation figures cached beside the staged copy (200 dense episodes from seed 10,000,000).

    .venv/bin/python scripts/seed_progress.py [--root runs/m25x] [--stage docs/results/m25x]

Reads JSON only; runs nothing.
"""

import argparse
import json
from pathlib import Path

ORDER = ("dmps", "vanilla", "rs", "am", "dmps-no-pred", "dmps-no-grad")


def wall_min(doc_path: Path) -> float:
    return json.loads(doc_path.read_text())["info"]["wall_s"] / 60


def rule_lines(stage: Path) -> dict[str, str]:
    """The latest verdict printed for each run folder (``log/rule.txt``)."""
    out = {}
    path = stage / "log" / "rule.txt"
    for line in path.read_text().splitlines() if path.exists() else []:
        folder, _, verdict = line.partition(": ")
        out["/".join(Path(folder).parts[-2:])] = verdict  # keyed by variant/seed<k>, whatever the root
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("runs/m25x"))
    parser.add_argument("--stage", type=Path, default=Path("docs/results/m25x"))
    opt = parser.parse_args()
    rules = rule_lines(opt.stage)
    print(
        "| variant | seed | rule | chosen iterate | min to chosen | min to end | collisions % | vehicle-robot "
        "| vehicle-vehicle | robot-robot | success % | delay s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for variant in ORDER:
        names = {p.name for base in (opt.root, opt.stage) for p in (base / variant).glob("seed*")}
        for name in sorted(names, key=lambda n: int(n[4:])):
            run, seed = opt.root / variant / name, name[4:]
            final = run / "final.json"
            staged = opt.stage / variant / name / "final.json"
            if not final.exists() and staged.exists():  # the run folder is on another machine
                final = None
            elif not final.exists():
                latest = run / "latest.json"
                steps = json.loads(latest.read_text())["info"]["agent_steps"] / 1e6 if latest.exists() else 0.0
                print(f"| {variant} | {seed} | training ({steps:.1f}M) | | | | | | | | | |")
                continue
            verdict = rules.get(f"{variant}/{name}", "not checked").split(";")[0]
            end = "" if final is None else f"{wall_min(final):.1f}"
            if not staged.exists():
                print(f"| {variant} | {seed} | {verdict} | | | {end} | | | | | | |")
                continue
            taken = json.loads(staged.read_text())["taken_from"]
            chosen = f"{wall_min(staged):.1f}"  # the staged copy is the chosen iterate's own record
            cached = staged.parent / "eval_dense_200.json"
            if not cached.exists():
                row = "| | | | | |"
            else:
                m = json.loads(cached.read_text())["metrics"]
                keys = ("collision_rate", "vr_collision_rate", "vv_collision_rate", "rr_collision_rate", "success_rate")
                row = "| " + " | ".join(f"{m[k]['value']:.2f}" for k in (*keys, "avg_delay_s")) + " |"
            iterate = f"{taken['agent_steps'] / 1e6:.1f}M"
            print(f"| {variant} | {seed} | {verdict} | {iterate} | {chosen} | {end} {row}")


if __name__ == "__main__":
    main()
