"""Evaluation of the shipped models: Tables I and II beside the paper's figures, and the plots.

``table1`` holds every evaluated variant (the ablations' paper figures come from Table II);
``table2`` holds the ablations and full DMPS.

Every variant is evaluated on the same scenarios (dense traffic, seeds from ``EVAL_SEED0``), one
run per shipped training seed; a method-level figure is the mean and std over training seeds.
"""

from __future__ import annotations

import ast
import hashlib
import itertools
import json
import math
import statistics
from collections.abc import Callable, Iterable
from pathlib import Path

from dmps_verify.policies import MODELS_DIR, load_policy, shipped_seeds
from dmps_verify.simulate import run_episodes, scenarios_for
from sim.metrics import rate

EVAL_SEED0 = 10_000_000
"""Evaluation scenarios are drawn from seeds the trainer never uses (it uses seed * 1e6 + k)."""

PAPER_TABLE1 = {
    "vanilla": {"collision_rate": 18.5, "vr_collision_rate": 12.1, "success_rate": 25.4, "avg_delay_s": 12.5},
    "rs": {"collision_rate": 11.2, "vr_collision_rate": 6.8, "success_rate": 52.3, "avg_delay_s": 14.8},
    "am": {"collision_rate": 7.1, "vr_collision_rate": 3.5, "success_rate": 61.5, "avg_delay_s": 18.2},
    "dmps": {"collision_rate": 4.8, "vr_collision_rate": 2.9, "success_rate": 81.6, "avg_delay_s": 14.2},
}
PAPER_TABLE2 = {
    "dmps-no-pred": {"collision_rate": 9.2, "success_rate": 51.6},
    "dmps-no-grad": {"collision_rate": 6.1, "success_rate": 68.4},
    "dmps": {"collision_rate": 4.8, "success_rate": 81.6},
}
METRIC_KEYS = (
    "collision_rate",
    "vr_collision_rate",
    "success_rate",
    "timeout_rate",
    "avg_delay_s",
    "energy_kwh_per_100km",
    "jerk_rms_mps3",
)
LABELS = {
    "collision_rate": "collisions %",
    "vr_collision_rate": "vehicle-robot %",
    "vv_collision_rate": "vehicle-vehicle %",
    "rr_collision_rate": "robot-robot %",
    "success_rate": "success %",
    "timeout_rate": "time out %",
    "avg_delay_s": "delay s",
    "energy_kwh_per_100km": "energy kWh/100km",
    "jerk_rms_mps3": "jerk RMS m/s^3",
}


def timeout_rate(metrics: dict) -> dict:
    """The spawned agents still on the road at the episode limit, as a rate with its count and 95% interval.

    Every spawned agent ends in exactly one state (finished, collided, off the road, or still driving when
    the 45 s run out), so this is what the other three counts leave. The average delay counts only the
    agents that finish; this rate says how many did not finish without colliding or leaving the road."""
    spawned = metrics["agents_spawned"]
    ended = sum(metrics[k]["count"] for k in ("success_rate", "collision_rate", "offroad_rate"))
    if not 0 <= ended <= spawned:
        raise ValueError(f"outcome counts {ended} do not fit within the {spawned} agents spawned")
    return rate(spawned - ended, spawned)


def _aggregate(per_seed: list[dict]) -> dict:
    out = {}
    for key in METRIC_KEYS:
        vals = [m[key]["value"] for m in per_seed]
        finite = [v for v in vals if math.isfinite(v)]
        out[key] = {
            "mean": statistics.fmean(finite) if finite else math.nan,
            "std": statistics.stdev(finite) if len(finite) > 1 else 0.0,
            "per_seed": vals,
        }
    return out


def source_digest(source: str) -> str:
    """What a source file's fingerprint covers: its syntax tree without docstrings (comments are never in
    it), so that editing prose leaves the cached evaluations valid while any change to the code does not.
    ``ast.dump``'s format belongs to the Python version, so another version recomputes (only conservative)."""
    tree = ast.parse(source)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, include_attributes=False)


PROJECT_PACKAGES = ("sim", "controllers", "dmps_verify", "falsification")
ROOT = Path(__file__).resolve().parent.parent


def _module_file(name: str) -> Path | None:
    base = ROOT.joinpath(*name.split("."))
    for f in (base.with_suffix(".py"), base / "__init__.py"):
        if f.is_file():
            return f
    return None


def import_closure(roots: Iterable[Path]) -> list[Path]:
    """The project's source files that ``roots`` import, directly or through one another, the roots included.

    Static: every import statement counts, at module level or inside a function, and so does each package
    on the way to a module (its ``__init__.py`` runs first). A relative import is refused, so that nothing
    escapes the closure unseen."""
    seen: set[Path] = set()
    todo = [Path(r).resolve() for r in roots]
    while todo:
        f = todo.pop()
        if f in seen:
            continue
        seen.add(f)
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    raise ValueError(f"{f}: relative import on line {node.lineno}")
                names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            else:
                continue
            for name in names:
                parts = name.split(".")
                if parts[0] not in PROJECT_PACKAGES:
                    continue
                for k in range(1, len(parts) + 1):
                    m = _module_file(".".join(parts[:k]))
                    if m is not None:
                        todo.append(m)
    return sorted(seen)


def sources_digest(files: Iterable[Path]) -> str:
    """sha256 over the files' paths and ``source_digest``s."""
    h = hashlib.sha256()
    for f in files:
        h.update(f.relative_to(ROOT).as_posix().encode())
        h.update(source_digest(f.read_text()).encode())
    return h.hexdigest()


def evaluation_sources() -> list[Path]:
    """The sources an evaluation rollout runs: the policy loader and the episode runner, and everything
    of the project they import (``import_closure``)."""
    return import_closure([ROOT / "dmps_verify" / "policies.py", ROOT / "dmps_verify" / "simulate.py"])


def code_fingerprint() -> str:
    """``sources_digest`` of ``evaluation_sources``: a cached evaluation is reused only while none of them
    has changed, and edits elsewhere (the NMPC, the falsification engine, the CLI) leave it valid."""
    return sources_digest(evaluation_sources())


def evaluate(
    variants: list[str],
    episodes: int,
    density: str = "dense",
    models_root: Path = MODELS_DIR,
    batch_size: int = 64,
    progress: Callable[[str], None] | None = None,
    fresh: bool = False,
) -> dict:
    """Runs every shipped seed of each variant; returns ``{variant: {metric: {...}, "seeds": [...]}}``.

    Each seed's metrics are kept beside its checkpoint (``eval_<density>_<episodes>.json``, keyed
    by the checkpoint's sha256, the density, the episode count and the first scenario seed) and
    reused while that key matches, so evaluations can run in parallel over disjoint variants and
    be tabulated once. ``fresh`` re-runs every seed."""
    scenarios = scenarios_for(density, episodes, EVAL_SEED0)
    code = code_fingerprint()
    run_key = {"density": density, "episodes": episodes, "first_seed": EVAL_SEED0}
    results = {}
    for variant in variants:
        seeds = shipped_seeds(variant, models_root)
        if not seeds:
            raise FileNotFoundError(f"no shipped checkpoints for {variant!r} under {models_root / variant}")
        per_seed, history = [], []
        for folder in seeds:
            final = json.loads((folder / "final.json").read_text())
            key = {"checkpoint_sha256": final["sha256"], "code_sha256": code, **run_key}
            cache = folder / f"eval_{density}_{episodes}.json"
            cached = json.loads(cache.read_text()) if cache.exists() and not fresh else None
            if cached is not None and cached.get("key") == key:
                if progress:
                    progress(f"{variant} {folder.name}: cached ({cache.name})")
                metrics = cached["metrics"]
            else:
                if progress:
                    progress(f"{variant} {folder.name}")
                policy = load_policy(folder)
                metrics = run_episodes(scenarios, policy, policy.cfg, batch_size=batch_size).metrics
                cache.write_text(json.dumps({"key": key, "metrics": metrics}, indent=1) + "\n")
            per_seed.append({**metrics, "timeout_rate": timeout_rate(metrics)})
            history.append(final["info"]["history"])
        results[variant] = {
            **_aggregate(per_seed),
            "seeds": [f.name for f in seeds],
            "episodes": episodes,
            "raw": per_seed,
            "history": history,
        }
    return results


def _fmt(entry: dict) -> str:
    """Two decimals throughout, so that a mean next to the paper's figure (4.84 against 4.8) reads as the claims
    below the table judge it."""
    if not math.isfinite(entry["mean"]):
        return "n/a"
    return f"{entry['mean']:.2f} +- {entry['std']:.2f}"


def welch_p(a: list[float], b: list[float]) -> float:
    """Two-sided p-value of Welch's t-test (unequal variances); nan where both samples are constant."""
    from scipy import stats

    return float(stats.ttest_ind(a, b, equal_var=False).pvalue)


def t_interval(xs: list[float], level: float = 0.95) -> tuple[float, float]:
    """Student-t confidence interval of the mean of ``xs`` (at least two values)."""
    from scipy import stats

    m, se = statistics.fmean(xs), statistics.stdev(xs) / math.sqrt(len(xs))
    h = float(stats.t.ppf(0.5 + level / 2, len(xs) - 1)) * se
    return m - h, m + h


def paper_claims(results: dict) -> list[dict]:
    """The paper's claims that issue 3 checks, each decided on the seed means of ``results``:
    ``{"claim", "holds" (True, False, or None when a variant is missing), "detail", "evidence"}``.
    The method-level comparisons are among Table I's four methods.

    ``evidence`` says how far the seeds bear the verdict out, where per-seed values are there (else
    None): a comparison gives the difference of the means and the two-sided Welch t-test over the
    training seeds (``welch``; for "lowest" or "highest", against the nearest rival), a threshold the
    95% t interval of the mean. With a handful of seeds a side these are a guide to the noise; the verdict
    stays the one on the means."""
    mean = {v: {k: r[k]["mean"] for k in METRIC_KEYS} for v, r in results.items()}
    methods = [v for v in PAPER_TABLE1 if v in mean]
    claims = []

    def seeds(v: str, key: str) -> list[float] | None:
        vals = results[v][key].get("per_seed")
        vals = [x for x in vals if math.isfinite(x)] if vals else []
        return vals if len(vals) > 1 else None

    def add(claim: str, needs: list[str], test, detail, evidence=None) -> None:
        ok = all(v in mean for v in needs)
        claims.append(
            {
                "claim": claim,
                "holds": bool(test()) if ok else None,
                "detail": detail() if ok else "n/a",
                "evidence": evidence() if ok and evidence else None,
            }
        )

    def compare(a: str, b: str, key: str) -> dict | None:
        """``a`` against ``b`` on ``key``: difference of the seed means and Welch's test."""
        xa, xb = seeds(a, key), seeds(b, key)
        if xa is None or xb is None:
            return None
        p, diff = welch_p(xa, xb), statistics.fmean(xa) - statistics.fmean(xb)
        text = f"{a} - {b} = {diff:+.2f}, Welch p = "
        return {
            "against": b,
            "diff": diff,
            "welch_p": p if math.isfinite(p) else None,
            "text": text + ("n/a" if not math.isfinite(p) else f"{p:.2g}") + f" over {len(xa)} and {len(xb)} seeds",
        }

    def rival(v: str, key: str, best) -> dict | None:
        """``v`` against the best of the other methods on ``key`` (``best``: min or max)."""
        others = [u for u in methods if u != v]
        return compare(v, best(others, key=lambda u: mean[u][key]), key) if others else None

    def interval(v: str, key: str) -> dict | None:
        xs = seeds(v, key)
        if xs is None:
            return None
        lo, hi = t_interval(xs)
        return {"ci95": [lo, hi], "text": f"95% t interval of the mean {lo:.2f}-{hi:.2f} over {len(xs)} seeds"}

    def ranked(key: str) -> str:
        return "ascending: " + ", ".join(f"{v} {mean[v][key]:.2f}" for v in sorted(methods, key=lambda v: mean[v][key]))

    full = ["vanilla", "rs", "am", "dmps"]
    col, suc, dly = "collision_rate", "success_rate", "avg_delay_s"
    add(
        "DMPS-MAPPO has the lowest collision rate",
        full,
        lambda: (
            min(methods, key=lambda v: mean[v][col]) == "dmps"
            and sum(mean[v][col] == mean["dmps"][col] for v in methods) == 1
        ),
        lambda: ranked(col),
        lambda: rival("dmps", col, min),
    )
    add(
        "DMPS-MAPPO has the highest success rate",
        full,
        lambda: max(methods, key=lambda v: mean[v][suc]) == "dmps",
        lambda: ranked(suc),
        lambda: rival("dmps", suc, max),
    )
    add(
        "Vanilla MAPPO has the highest collision rate",
        full,
        lambda: max(methods, key=lambda v: mean[v][col]) == "vanilla",
        lambda: ranked(col),
        lambda: rival("vanilla", col, max),
    )
    add(
        "AM-MAPPO has the longest delay",
        full,
        lambda: max(methods, key=lambda v: mean[v][dly]) == "am",
        lambda: ranked(dly),
        lambda: rival("am", dly, max),
    )
    add(
        "DMPS-MAPPO collisions <= 4.8%",
        ["dmps"],
        lambda: mean["dmps"][col] <= 4.8,
        lambda: f"{mean['dmps'][col]:.2f}%",
        lambda: interval("dmps", col),
    )
    add(
        "DMPS-MAPPO success >= 81.6%",
        ["dmps"],
        lambda: mean["dmps"][suc] >= 81.6,
        lambda: f"{mean['dmps'][suc]:.2f}%",
        lambda: interval("dmps", suc),
    )
    for abl in ("dmps-no-pred", "dmps-no-grad"):
        add(
            f"{abl} collides more than DMPS-MAPPO",
            ["dmps", abl],
            lambda a=abl: mean[a][col] > mean["dmps"][col],
            lambda a=abl: f"{a} {mean[a][col]:.2f}% vs dmps {mean['dmps'][col]:.2f}%",
            lambda a=abl: compare(a, "dmps", col),
        )
    return claims


COUNTED = (
    "collision_rate",
    "vr_collision_rate",
    "vv_collision_rate",
    "rr_collision_rate",
    "success_rate",
    "timeout_rate",
)
"""The rates that each seed's table row gives with their count and 95% interval (DESIGN.md section 5)."""


def per_seed_lines(rows: dict) -> list[str]:
    """Markdown for each seed's rates: percent, count of agents, and the 95% interval the metrics carry."""
    if not any("raw" in r for r in rows.values()):
        return []

    def cell(m: dict) -> str:
        if "count" not in m:
            return f"{m['value']:.2f}"
        lo, hi = m["ci95"]
        return f"{m['value']:.2f} ({m['count']}/{m['of']}; {lo:.2f}-{hi:.2f})"

    lines = [
        "",
        "Per training seed: percent (count / agents; 95% interval), delay over the agents that finished. Time out:",
        "the spawned agents still driving at the 45 s limit, so neither finished nor counted in the delay:",
        "",
        "| method | seed | " + " | ".join(LABELS.get(k, k) for k in COUNTED) + " | delay s |",
        "|" + "---|" * (3 + len(COUNTED)),
    ]
    for v, r in rows.items():
        for seed, m in zip(r["seeds"], r.get("raw", []), strict=False):
            cells = [cell(m[k]) if k in m else "-" for k in COUNTED]
            delay = m.get("avg_delay_s", {}).get("value", math.nan)
            lines.append(f"| {v} | {seed} | " + " | ".join(cells) + f" | {delay:.2f} |")
    return lines


def write_tables(results: dict, out: Path) -> list[Path]:
    """``table1.md/json`` (methods) and ``table2.md/json`` (ablations), paper figures beside ours."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    paper_all = {**PAPER_TABLE2, **PAPER_TABLE1}
    for name, paper, keys in (
        (
            "table1",
            {v: paper_all.get(v, {}) for v in results},
            (
                "collision_rate",
                "vr_collision_rate",
                "success_rate",
                "timeout_rate",
                "avg_delay_s",
                "energy_kwh_per_100km",
                "jerk_rms_mps3",
            ),
        ),
        ("table2", PAPER_TABLE2, ("collision_rate", "success_rate")),
    ):
        rows = {v: r for v, r in results.items() if v in paper}
        if not rows:
            continue
        doc = {v: {k: {kk: r[k][kk] for kk in ("mean", "std", "per_seed")} for k in keys} for v, r in rows.items()}
        for v in doc:
            doc[v]["paper"] = paper[v]
            doc[v]["seeds"] = rows[v]["seeds"]
            doc[v]["episodes_per_seed"] = rows[v]["episodes"]
            if name == "table1" and "raw" in rows[v]:
                doc[v]["per_seed_counts"] = {
                    seed: {k: m[k] for k in COUNTED if k in m}
                    for seed, m in zip(rows[v]["seeds"], rows[v]["raw"], strict=True)
                }
        (out / f"{name}.json").write_text(json.dumps(doc, indent=2) + "\n")
        head = "| method | " + " | ".join(f"{LABELS[k]} (ours) | {LABELS[k]} (paper)" for k in keys) + " |"
        lines = [head, "|" + "---|" * (1 + 2 * len(keys))]
        for v, r in rows.items():
            cells = []
            for k in keys:
                cells.append(_fmt(r[k]))
                p = paper[v].get(k)
                cells.append("-" if p is None else f"{p:g}")
            lines.append(f"| {v} | " + " | ".join(cells) + " |")
        n_seeds = "/".join(map(str, sorted({len(r["seeds"]) for r in rows.values()})))
        n_eps = "/".join(map(str, sorted({r["episodes"] for r in rows.values()})))
        lines += ["", f"Mean +- std over {n_seeds} training seeds, {n_eps} dense episodes per seed."]
        if name == "table1":
            claims = paper_claims(results)
            (out / "claims.json").write_text(json.dumps(claims, indent=2) + "\n")
            written.append(out / "claims.json")
            verdict = {True: "holds", False: "**does not hold**", None: "not checked (variant missing)"}
            lines += [
                "",
                "The paper's figures come from CARLA; ours from this project's simulator, with the models trained",
                "here. Where they differ, the difference is what these models do in this simulator: nothing was",
                "tuned to match (docs/RESULTS.md discusses why).",
                "",
                "The paper's claims on these means:",
                "",
            ]
            lines += [
                f"- {c['claim']}: {verdict[c['holds']]} ({c['detail']}"
                + (f"; {c['evidence']['text']}" if c["evidence"] else "")
                + ")"
                for c in claims
            ]
            lines += [
                "",
                "Each verdict is on the means, as the issue states them. Beside it, how far the seeds bear it",
                "out: Welch's two-sided t-test between the training seeds of the two methods (for 'lowest' or",
                "'highest', against the nearest rival), or the 95% t interval of the mean for a threshold. With",
                f"{n_seeds} seeds a side a p-value near 1 means the seeds cannot tell the two apart.",
                "",
                "The delay (DESIGN.md section 5) is over the agents that finish. An agent still driving at the",
                "45 s limit adds nothing to it; the time out column counts those agents (of those spawned).",
                "scripts/delay_breakdown.py splits the delay by class, compares methods on the agents both",
                "bring home, and counts each time-out at the delay it had built by the limit.",
            ]
            lines += per_seed_lines(rows)
        (out / f"{name}.md").write_text("\n".join(lines) + "\n")
        written += [out / f"{name}.md", out / f"{name}.json"]
    return written


def training_curve(histories: list[list[dict]], points: int = 30):
    """Smoothed mean and std of the training reward over seeds, per iteration.

    Each seed's history runs to its shipped iterate, so the seeds' curves differ in length. The
    curve runs to the longest; at each iteration it is over the seeds that reached it. Each seed is
    smoothed on its own (a centred moving average over about 1/``points`` of the shortest run).

    Returns ``(agent_steps, mean, std, n_seeds)`` as arrays of the longest curve's length.
    """
    import numpy as np

    if not histories or not all(histories):
        raise ValueError("every seed needs a non-empty training history")
    k = max(1, min(len(h) for h in histories) // points)
    longest = max(histories, key=len)
    length = len(longest) - k + 1
    x = np.array([h["agent_steps"] for h in longest], dtype=float)[(k - 1) // 2 :][:length]
    ys = np.full((len(histories), length), np.nan)
    for i, hist in enumerate(histories):
        # On the longest run's agent-steps, so seeds with other rollout sizes line up too.
        xi = np.array([h["agent_steps"] for h in hist], dtype=float)[(k - 1) // 2 :]
        y = np.convolve([h["step_reward"] for h in hist], np.ones(k) / k, mode="valid")
        ys[i] = np.interp(x, xi[: len(y)], y, left=np.nan, right=np.nan)
    n = np.isfinite(ys).sum(0)
    mean = np.nanmean(ys, 0)
    std = np.sqrt(np.nanmean((ys - mean) ** 2, 0))
    return x, mean, std, n


def write_plots(results: dict, out: Path) -> list[Path]:
    """Training curves (cf. Fig. 3), bars of collisions (Fig. 4), success and delay (Fig. 5),
    the ablation (Fig. 6), and energy and jerk per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, ax = plt.subplots(figsize=(7, 4))
    for v, r in results.items():
        x, m, s, n = training_curve(r["history"])
        full = n == len(r["history"])
        (line,) = ax.plot(np.where(full, x, np.nan), np.where(full, m, np.nan), label=v)
        ax.fill_between(x, m - s, m + s, where=full, alpha=0.2, color=line.get_color())
        # Past the shortest seed's shipped iterate the mean is over the seeds that trained on to there.
        fewer = ~full
        fewer[:-1] |= fewer[1:]  # joined to the solid part
        ax.plot(np.where(fewer, x, np.nan), m, ls="--", lw=1, color=line.get_color())
        end_x = np.array([h[-1]["agent_steps"] for h in r["history"]], dtype=float)
        end_y = m[np.searchsorted(x, end_x).clip(0, len(x) - 1)]
        ax.plot(end_x, end_y, ls="none", marker="o", ms=3, color=line.get_color())
    # Curriculum stage changes (history rows name the scenario density they were trained on): the
    # reward drops where the traffic gets denser, which is the schedule, not a collapse.
    switches = {}
    for r in results.values():
        for hist in r["history"]:
            for prev, row in itertools.pairwise(hist):
                if prev.get("density") and row.get("density") and prev["density"] != row["density"]:
                    switches.setdefault((prev["density"], row["density"]), row["agent_steps"])
    for (a, b), x in switches.items():
        ax.axvline(x, color="0.4", ls=":", lw=1)
        ax.annotate(f"{a} -> {b}", (x, 1.0), xycoords=("data", "axes fraction"), fontsize=7, ha="left", va="top")
    ax.set_xlabel("agent-steps")
    ax.set_ylabel("mean reward per agent-step (training)")
    ax.set_title("Training curves (mean +- std over seeds; dashed: fewer seeds; dots: shipped iterates)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "fig3_training.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    paper = {**PAPER_TABLE1, **PAPER_TABLE2}

    def bars(keys, variants, fname, title):
        variants = [v for v in variants if v in results]
        if not variants:
            return
        fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3.6))
        axes = np.atleast_1d(axes)
        for ax, key in zip(axes, keys, strict=True):
            means = [results[v][key]["mean"] for v in variants]
            stds = [results[v][key]["std"] for v in variants]
            ax.bar(variants, means, yerr=stds, capsize=3, color="tab:blue", alpha=0.8, label="ours")
            # Five seeds are few enough to show: each seed's own figure, spread a little across its bar.
            for i, v in enumerate(variants):
                ys = [y for y in results[v][key]["per_seed"] if math.isfinite(y)]
                xs = i + (np.linspace(-0.2, 0.2, len(ys)) if len(ys) > 1 else np.zeros(len(ys)))
                ax.scatter(xs, ys, s=9, color="black", zorder=4, label="seeds" if i == 0 else None)
            pv = [paper.get(v, {}).get(key) for v in variants]
            if any(p is not None for p in pv):
                xs = [v for v, p in zip(variants, pv, strict=True) if p is not None]
                ax.scatter(
                    xs, [p for p in pv if p is not None], color="tab:red", marker="_", s=400, zorder=5, label="paper"
                )
            if key != "avg_delay_s":
                ax.set_title(LABELS[key])
            else:
                ax.set_title("delay s (agents that finished)")
                # The delay leaves out the agents still driving at the limit; how many that is belongs beside it.
                for i, v in enumerate(variants):
                    share = results[v]["timeout_rate"]["mean"]
                    top = means[i] + stds[i]
                    if math.isfinite(share):
                        ax.annotate(
                            f"{share:.0f}% time out",
                            (i, top if math.isfinite(top) else 0.0),
                            textcoords="offset points",
                            xytext=(0, 3),
                            ha="center",
                            fontsize=7,
                        )
            ax.tick_params(axis="x", rotation=30)
        # Beside the panels, where it hides no bar, seed or paper mark.
        fig.legend(*axes[0].get_legend_handles_labels(), fontsize=8, loc="center right")
        fig.suptitle(f"{title} (bars: mean +- std over seeds)")
        fig.tight_layout(rect=(0, 0, 0.9, 1))
        paths.append(out / fname)
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    methods = ["vanilla", "rs", "am", "dmps"]
    bars(("collision_rate", "vr_collision_rate"), methods, "fig4_collisions.png", "Collisions, dense traffic")
    bars(("success_rate", "avg_delay_s"), methods, "fig5_success_delay.png", "Success and delay, dense traffic")
    bars(("collision_rate", "success_rate"), ["dmps-no-pred", "dmps-no-grad", "dmps"], "fig6_ablation.png", "Ablation")
    bars(("energy_kwh_per_100km", "jerk_rms_mps3"), list(results), "energy_jerk.png", "Energy and jerk per variant")
    return paths
