"""Tabulates ``am_stuck_diag.py --json`` summaries, mean +- std over the seeds of each variant.

    .venv/bin/python scripts/am_stuck_table.py SUMMARY.json [SUMMARY.json ...]

One row per variant and class: how many agents finish and time out a seed; the share of the timed-out
agents' active steps that they stand held by AM-MAPPO's mask or wait with a start allowed; their mean speed
(percent of the class's top speed); the shares of them moving and held at the limit; how long those held
had been held without a break (the median agent's, averaged over seeds); and the share of those whose
nearest agent is held too.
A cell averages the seeds with an agent to average over, and names their number when some seeds have none.
"""

import json
import sys
from collections import defaultdict

import numpy as np

COLUMNS = (
    ("finish / time out, a seed", None),
    ("time-outs' steps held %", ("timed_out", "held")),
    ("waits %", ("timed_out", "waits")),
    ("mean speed % of top", ("timed_out", "speed_pct_of_max")),
    ("moving at the limit %", ("at_limit", "moving")),
    ("held at the limit %", ("at_limit", "held")),
    ("held for, median s", ("held_for_s_p10_p50_p90", 1)),
    ("nearest agent held too %", ("nearest", "itself_held")),
)


def cell(values: list[float], seeds: int) -> str:
    """Mean +- std over the seeds that give a value; fewer than ``seeds`` of them are named."""
    if not values:
        return "-"
    text = f"{np.mean(values):.1f}" + (f" +- {np.std(values, ddof=1):.1f}" if len(values) > 1 else "")
    if len(values) == seeds:
        return text
    return f"{text} ({len(values)} seed{'s' if len(values) > 1 else ''})"


def table(summaries: list[dict]) -> str:
    by_variant = defaultdict(list)
    for s in summaries:
        by_variant[s["variant"]].append(s)
    lines = [
        "| variant | class | seeds | " + " | ".join(c for c, _ in COLUMNS) + " |",
        "|---|---|---|" + "---|" * len(COLUMNS),
    ]
    for variant, runs in by_variant.items():
        for cls in ("vehicles", "robots"):
            cells = []
            for _, key in COLUMNS:
                if key is None:
                    fin = [r[cls]["finished"]["agents"] for r in runs]
                    out = [r[cls]["timed_out"]["agents"] for r in runs]
                    cells.append(f"{np.mean(fin):.1f} / {np.mean(out):.1f}")
                    continue
                values = [r[cls][key[0]][key[1]] for r in runs if r[cls]["timed_out"]["agents"] and key[0] in r[cls]]
                cells.append(cell(values, len(runs)))
            lines.append(f"| {variant} | {cls} | {len(runs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    summaries = []
    for path in sys.argv[1:]:
        with open(path) as f:
            summaries.append(json.load(f))
    episodes = {(s["episodes"], s["seed0"]) for s in summaries}
    if len(episodes) != 1:
        sys.exit(f"the summaries come from different scenario sets: {sorted(episodes)}")
    n, seed0 = episodes.pop()
    print(f"{n} dense episodes a seed from scenario seed {seed0}; mean +- std over seeds\n")
    print(table(summaries))
