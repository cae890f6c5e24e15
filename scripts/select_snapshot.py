"""Validates every snapshot of one training run (``TrainArgs.snapshot_every``) and ``final``, and names the
one with the best score, success % minus collision % (deterministic policy, validation scenarios).

    .venv/bin/python scripts/select_snapshot.py RUN_DIR DENSITY EPISODES [--seed0 S] [--json OUT]

Scenarios come from the validation seeds (20,000,000 on) by default, never the evaluation set of
``dmps-verify evaluate`` (10,000,000 on), so a choice made here leaves the evaluation untouched. The
score was fixed before any snapshot was validated (docs/RESULTS.md, twenty-second session). A diagnostic
for docs/RESULTS.md; it copies nothing.
"""

import json
import re
from pathlib import Path

from diag_args import checkpoint_parser, run_and_report
from rich.progress import track

from dmps_verify.policies import load_policy


def candidates(folder: Path) -> list[str]:
    """The run's snapshot names by agent-steps, then ``final``."""
    snaps = sorted(
        (p.stem for p in folder.glob("snap*.json") if re.fullmatch(r"snap\d+", p.stem)), key=lambda n: int(n[4:])
    )
    if not snaps:
        raise SystemExit(f"{folder}: no snapshots (train with --set snapshot_every=N)")
    return [*snaps, "final"]


def score(metrics: dict) -> float:
    """Success % minus collision %, the selection score."""
    return metrics["success_rate"]["value"] - metrics["collision_rate"]["value"]


def main() -> None:
    parser = checkpoint_parser(__doc__)
    parser.add_argument("--json", type=Path, default=None, help="write the rows and the choice here")
    opt = parser.parse_args()
    folder = Path(opt.folder)
    rows = []
    for name in track(candidates(folder), description=f"validating {folder.name}"):
        pol = load_policy(folder, name)
        m = run_and_report(opt, pol, pol.cfg, detail=f"{name}: ").metrics
        rows.append(
            {
                "name": name,
                "collisions": m["collision_rate"]["value"],
                "success": m["success_rate"]["value"],
                "score": score(m),
            }
        )
    best = max(rows, key=lambda r: r["score"])
    print(f"{folder} ({opt.episodes} {opt.density} episodes from seed {opt.seed0}): best {best['name']}")
    if opt.json:
        opt.json.write_text(json.dumps({"seed0": opt.seed0, "episodes": opt.episodes, "rows": rows, "best": best}))


if __name__ == "__main__":
    main()
