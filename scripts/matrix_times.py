"""The time test of a staged matrix (docs/RESULTS.md, "The two-thread matrix"): for every staged seed, the
training loop's minutes to its chosen iterate (``info.wall_s`` of the staged ``final.json``) and the training
process's wall-clock (``log/times.tsv``, or ``log/imported_times.tsv`` for the runs made before the matrix),
as a markdown table with each variant's worst seed and the count over the budget.

    .venv/bin/python scripts/matrix_times.py [--stage docs/results/m2t] [--budget-min 45]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from controllers.variants import VARIANTS


def train_seconds(log: Path) -> dict[tuple[str, str], float]:
    """``(variant, seed) -> seconds`` of the ``train`` steps in the matrix's own log, then the imported log's
    for seeds the matrix did not train itself."""
    out: dict[tuple[str, str], float] = {}
    for name in ("imported_times.tsv", "times.tsv"):  # the matrix's own log wins
        path = log / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines():
            fields = line.split("\t")
            if len(fields) >= 4 and fields[0] == "train":
                out[(fields[1], fields[2])] = float(fields[3])
    return out


def seed_rows(stage: Path) -> dict[str, list[tuple[str, float, float | None]]]:
    """``variant -> [(seed, minutes to the chosen iterate, training process seconds or None)]``, seeds in
    numeric order, over the seeds whose evaluation is staged (the ones that count)."""
    seconds = train_seconds(stage / "log")
    rows: dict[str, list[tuple[str, float, float | None]]] = {}
    for variant in VARIANTS:
        folders = [f for f in (stage / variant).glob("seed*") if (f / "eval_dense_200.json").exists()]
        folders.sort(key=lambda f: int(f.name.removeprefix("seed")))
        rows[variant] = []
        for f in folders:
            info = json.loads((f / "final.json").read_text())["info"]
            seed = f.name.removeprefix("seed")
            rows[variant].append((seed, info["wall_s"] / 60.0, seconds.get((variant, seed))))
    return rows


def table(rows: dict[str, list[tuple[str, float, float | None]]], budget_min: float) -> str:
    lines = [
        f"| variant | seeds: minutes to the chosen iterate (training process, min) | worst | over {budget_min:g} |",
        "|---|---|---|---|",
    ]
    for variant, seeds in rows.items():
        if not seeds:
            lines.append(f"| {variant} | none staged | - | - |")
            continue
        cells = ", ".join(f"seed {s} {m:.1f} ({'-' if t is None else f'{t / 60:.1f}'})" for s, m, t in seeds)
        over = [s for s, m, _ in seeds if m > budget_min]
        worst = max(m for _, m, _ in seeds)
        lines.append(f"| {variant} | {cells} | {worst:.1f} | {', '.join(over) if over else 'none'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--stage", type=Path, default=Path("docs/results/m2t"))
    p.add_argument("--budget-min", type=float, default=45.0)
    a = p.parse_args(argv)
    if not (a.stage / "log").is_dir():
        p.error(f"{a.stage} has no log/ folder; is it a staged matrix?")
    rows = seed_rows(a.stage)
    print(table(rows, a.budget_min))
    minutes = [m for seeds in rows.values() for _, m, _ in seeds]
    over = sum(m > a.budget_min for m in minutes)
    print(
        f"\n{len(minutes)} seeds staged; minutes to the chosen iterate {min(minutes):.1f}-{max(minutes):.1f}; "
        f"{over} over {a.budget_min:g}."
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
