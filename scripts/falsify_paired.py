"""Paired comparison of controllers over the same falsification episodes.

Campaigns run with the same non-adaptive sampler, seed, batch size and base scenario propose the same
points, so episode k of one is episode k of another, under a different controller. For each campaign
folder (``summary.json`` and ``evals.json`` of ``dmps-verify falsify``) this prints the share of
episodes with an FCL-confirmed collision (and a vehicle-robot one) with Clopper-Pearson 95% intervals,
and against the first folder the discordant pairs and an exact McNemar test (two-sided binomial on
the discordant pairs), over the episodes all campaigns simulated.

    python scripts/falsify_paired.py DIR_A DIR_B [...] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from scipy.stats import binomtest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from falsification.campaign import clopper_pearson  # noqa: E402

SHARED = ("sampler", "seed", "batch_size", "scenario", "base_seed", "search_speeds", "search_routes")
"""Settings that name the episodes; the two optional dimensions are off in a summary that predates them."""


def load(folder: Path) -> tuple[dict, dict]:
    """(summary, {(generation, member): (confirmed, vehicle-robot confirmed)}) of the simulated episodes."""
    summary = json.loads((folder / "summary.json").read_text())
    doc = json.loads((folder / "evals.json").read_text())
    col = {f: k for k, f in enumerate(doc["fields"])}
    out = {}
    for r in doc["rows"]:
        if r[col["weighted"]] is None:
            continue
        hit = r[col["verdict"]] == "confirmed"
        out[(r[col["generation"]], r[col["member"]])] = (hit, hit and bool(r[col["vr_collided"]]))
    return summary, out


def compare(folders: list[Path]) -> dict:
    loaded = [load(f) for f in folders]
    ref = loaded[0][0]["config"]
    for f, (s, _) in zip(folders, loaded, strict=True):
        if s["config"]["sampler"] not in ("uniform", "sobol", "halton"):
            raise SystemExit(
                f"{f}: sampler {s['config']['sampler']!r} adapts to its controller; episodes are not paired"
            )
        for key in SHARED:
            mine, theirs = s["config"].get(key, False), ref.get(key, False)
            if mine != theirs:
                raise SystemExit(f"{f}: {key} = {mine!r}, not {theirs!r} as in {folders[0]}")
    common = sorted(set.intersection(*(set(e) for _, e in loaded)))
    base_eps = loaded[0][1]
    rows = []
    for f, (s, eps) in zip(folders, loaded, strict=True):
        row = {"folder": str(f), "controller": s["config"]["controller"], "episodes": len(common)}
        for key, k in (("collision", 0), ("vehicle_robot", 1)):
            n_hit = sum(eps[e][k] for e in common)
            lo, hi = clopper_pearson(n_hit, len(common))
            row[key] = {"count": n_hit, "share": n_hit / len(common) if common else float("nan"), "ci95": [lo, hi]}
            # discordant pairs against the first folder: it alone collides (b), this one alone (c)
            b = sum(base_eps[e][k] and not eps[e][k] for e in common)
            c = sum(eps[e][k] and not base_eps[e][k] for e in common)
            p = binomtest(b, b + c, 0.5).pvalue if b + c else 1.0
            row[key].update({"first_only": b, "this_only": c, "mcnemar_p": p})
        rows.append(row)
    return {"episodes": len(common), "rows": rows}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--json", type=Path, help="also write the table as JSON")
    args = ap.parse_args()
    res = compare(args.folders)
    print(f"{res['episodes']} episodes simulated by every campaign; McNemar against {args.folders[0]}")
    print(
        "| controller | collision episodes | 95% CP | vs first: first only / this only, p "
        "| vehicle-robot | 95% CP | vs first |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        c, v = r["collision"], r["vehicle_robot"]
        print(
            f"| {r['controller'][:40]} | {c['count']} ({100 * c['share']:.1f}%) | {100 * c['ci95'][0]:.1f}-"
            f"{100 * c['ci95'][1]:.1f}% | {c['first_only']} / {c['this_only']}, p {c['mcnemar_p']:.2g} "
            f"| {v['count']} ({100 * v['share']:.1f}%) | {100 * v['ci95'][0]:.1f}-{100 * v['ci95'][1]:.1f}% "
            f"| {v['first_only']} / {v['this_only']}, p {v['mcnemar_p']:.2g} |"
        )
    if args.json:
        args.json.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
