"""What changed between two runs of the same divergence campaign (same sampler, seed, scenario and checkpoint)?

Usage: ``python scripts/divergence_rerun_diff.py OLD_DIR NEW_DIR``, each a campaign folder holding its
``campaign.sqlite``. Rows are matched by evaluation index. It prints how many traces (digests) and verdicts agree,
then, per compared state matched by (episode, source, order), the classes that moved and the largest moves of
||a_d - a*||, and the episodes holding an unsafe correction in either run. Nothing is simulated again.
"""

from __future__ import annotations

import json
import math
import sqlite3
import sys
from pathlib import Path

UNSAFE = ("under-corrected", "wrong direction")


def load(folder: Path) -> dict[int, dict]:
    """Evaluation index -> the row's digest, verdict and compared states."""
    con = sqlite3.connect(f"file:{folder / 'campaign.sqlite'}?mode=ro", uri=True)
    rows = {}
    for idx, sha, verdict, states in con.execute("SELECT idx, trace_sha256, verdict, states FROM evals"):
        rows[idx] = {"sha": sha, "verdict": verdict, "states": json.loads(states) if states else []}
    con.close()
    return rows


def keyed(states: list[dict]) -> dict[tuple[str, int], dict]:
    """The states by (source, order among the episode's states of that source)."""
    seen: dict[str, int] = {}
    out = {}
    for s in states:
        k = seen.get(s["source"], 0)
        seen[s["source"]] = k + 1
        out[(s["source"], k)] = s
    return out


def gap(a: float | None, b: float | None) -> float:
    """|a - b|, with a missing or NaN distance (no safe action) equal only to another such."""
    a_none, b_none = a is None or math.isnan(a), b is None or math.isnan(b)
    if a_none or b_none:
        return 0.0 if a_none and b_none else math.inf
    return abs(a - b)


def unsafe_episodes(rows: dict[int, dict]) -> set[int]:
    return {i for i, r in rows.items() if any(s["classification"] in UNSAFE for s in r["states"])}


def main() -> None:
    old, new = load(Path(sys.argv[1])), load(Path(sys.argv[2]))
    both = sorted(set(old) & set(new))
    simulated = [i for i in both if old[i]["sha"] is not None or new[i]["sha"] is not None]
    same_sha = sum(old[i]["sha"] == new[i]["sha"] for i in simulated)
    same_verdict = sum(old[i]["verdict"] == new[i]["verdict"] for i in simulated)
    print(f"rows: old {len(old)}, new {len(new)}, both {len(both)}; simulated {len(simulated)}")
    print(f"same trace digest {same_sha}/{len(simulated)}, same verdict {same_verdict}/{len(simulated)}")
    moved, same_states, pairs = [], 0, 0
    for i in both:
        a, b = keyed(old[i]["states"]), keyed(new[i]["states"])
        for src in sorted(set(a) & set(b)):
            sa, sb = a[src], b[src]
            pairs += 1
            same_states += (sa["t_s"], sa["agent"]) == (sb["t_s"], sb["agent"])
            delta = gap(sa.get("dmps_to_mpc"), sb.get("dmps_to_mpc"))
            relocated = (sa["t_s"], sa["agent"]) != (sb["t_s"], sb["agent"])
            if sa["classification"] != sb["classification"] or delta > 1e-6 or relocated:
                moved.append((delta, i, src, sa, sb))
        for src in sorted(set(a) ^ set(b)):
            print(f"eval {i}: state {src!r} only in the {'old' if src in a else 'new'} run")
    print(f"states matched by (episode, source, order): {pairs}; same time and agent {same_states}")
    print(f"states whose class or ||a_d - a*|| (by > 1e-6), time or agent moved: {len(moved)}")
    for _, i, src, sa, sb in sorted(moved, key=lambda m: -m[0]):
        where = f"t {sa['t_s']} agent {sa['agent']}"
        if (sa["t_s"], sa["agent"]) != (sb["t_s"], sb["agent"]):
            where += f" -> t {sb['t_s']} agent {sb['agent']}"
        print(
            f"  eval {i} {src} ({where}): {sa['classification']} -> {sb['classification']}, "
            f"||a_d - a*|| {sa.get('dmps_to_mpc')} -> {sb.get('dmps_to_mpc')}"
        )
    uo, un = unsafe_episodes(old), unsafe_episodes(new)
    print(f"episodes with an unsafe correction: old {len(uo)} {sorted(uo)}, new {len(un)} {sorted(un)}")
    print(f"  only old {sorted(uo - un)}, only new {sorted(un - uo)}")


if __name__ == "__main__":
    main()
