"""A falsification campaign: search a base scenario's spawn times for collisions, or for the states where
DMPS's correction diverges most from the MPC-optimal safe action (DESIGN.md section 9).

Each generation the sampler proposes ``batch_size`` points; the valid ones are simulated as one
batch (or in chunks on Ray actors, ``falsification.backends``), every episode is checked with FCL
(``falsification.confirm``), and the generation's rows go to the campaign database before the
sampler is told the objective: the weighted robustness of ``falsification.rollout``, minimised, or
under the two-stage divergence objective the caller's scorer, which finds the critical states of each
cheap rollout and solves the NMPC only there, maximised. Invalid points rank last. ``budget`` counts
simulated episodes; invalid points are stored but not counted.

Resuming replays the stored generations through the sampler, which gives the same points
again (checked bit for bit), and simulates only what is missing. Each confirmed collision, and
each contact found only by the swept check, is also written as a standalone scenario file whose
``notes`` carry what a replay needs to reproduce its trace.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.stats import beta

from falsification.backends import LocalBackend
from falsification.rollout import Controller
from falsification.samplers import SAMPLERS, make_sampler
from falsification.space import SpawnSpace
from falsification.store import CampaignError, CampaignStore, EvalRow
from sim.config import SimConfig
from sim.fcl_check import fcl_version
from sim.scenario import Scenario

COUNTEREXAMPLE_VERDICTS = ("confirmed", "swept")
OBJECTIVES = ("robustness", "divergence")
"""``robustness``: the weighted robustness, minimised; ``divergence``: the largest ||a_d - a*|| over an episode's
compared states (DMPS's corrected action against the MPC-optimal safe one), maximised."""

Scorer = Callable[[list[Scenario], list], list[tuple[float, list[dict]]]]
"""The divergence objective: (scenarios, their EpisodeRecords) -> per episode (divergence, compared states). The
caller supplies it (``dmps_verify.falsify.divergence_scorer``: the NMPC and DMPS's correction live above this
package)."""
DB_NAME = "campaign.sqlite"


@dataclass(frozen=True)
class CampaignConfig:
    """What a campaign searches, and how. Everything but ``budget`` is its identity on resume."""

    budget: int = 10_000
    """Simulated episodes in all."""
    sampler: str = "cmaes"
    """One of ``falsification.samplers.SAMPLERS``."""
    seed: int = 0
    """Seed of the sampler."""
    batch_size: int = 64
    """Points per generation, simulated as one batch."""
    scenario: str = "dense"
    """Base scenario: a density (generated from ``base_seed``) or a scenario file's path."""
    base_seed: int = 0
    controller: str = ""
    """What drives the agents, as the caller names it (e.g. a checkpoint's sha256)."""
    search_speeds: bool = False
    """Search the initial speeds too (``SpawnSpace.search_speeds``)."""
    search_routes: bool = False
    """Search the agents' routes too (``SpawnSpace.search_routes``)."""
    code: str = ""
    """Fingerprint of the code that simulates and checks an episode, as the caller computes it: a resume
    under changed code would mix its results with the stored ones, so it is refused."""
    objective: str = "robustness"
    """One of ``OBJECTIVES``."""
    states_per_episode: int = 2
    """Divergence objective: the critical states compared with the NMPC per episode (up to half of them
    pre-collision states)."""
    nmpc_solver: str = "ipopt"
    """Divergence objective: the NMPC's solver (``controllers.nmpc.NMPCConfig.solver``)."""
    nmpc_wide_search: bool = False
    """Divergence objective: the NMPC's second pass where its first finds nothing (``NMPCConfig.wide_search``)."""

    def __post_init__(self):
        if self.budget < 1:
            raise ValueError(f"CampaignConfig.budget must be >= 1, got {self.budget}")
        if self.batch_size < 1:
            raise ValueError(f"CampaignConfig.batch_size must be >= 1, got {self.batch_size}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"CampaignConfig.sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"CampaignConfig.objective must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}")
        if self.states_per_episode < 1:
            raise ValueError(f"CampaignConfig.states_per_episode must be >= 1, got {self.states_per_episode}")
        if self.nmpc_solver != "ipopt":
            from controllers.nmpc import SOLVERS

            if self.nmpc_solver not in SOLVERS:
                raise ValueError(f"CampaignConfig.nmpc_solver must be one of {SOLVERS}, got {self.nmpc_solver!r}")

    def space(self, base: Scenario, cfg: SimConfig) -> SpawnSpace:
        """The search space this campaign samples."""
        return SpawnSpace(
            base,
            search_speeds=self.search_speeds,
            search_routes=self.search_routes,
            vehicle=cfg.vehicle,
            robot=cfg.robot,
        )

    def identity(self, base: Scenario) -> dict:
        d = asdict(self)
        d.pop("budget")
        if not self.search_speeds:  # added later: left out at its default, so that older campaigns resume
            d.pop("search_speeds")
        if not self.search_routes:
            d.pop("search_routes")
        if not self.code:  # a caller that computes no fingerprint
            d.pop("code")
        if self.objective == "robustness":  # the first objective; states_per_episode means nothing to it
            d.pop("objective")
            d.pop("states_per_episode")
        if self.objective == "robustness" or self.nmpc_solver == "ipopt":  # added later, as search_speeds
            d.pop("nmpc_solver")
        if self.objective == "robustness" or not self.nmpc_wide_search:
            d.pop("nmpc_wide_search")
        d["base_scenario"] = base.to_json()
        return d


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact binomial interval for k successes in n trials."""
    if n == 0:
        return 0.0, 1.0
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def _row(idx, gen, member, point, scen, rec, conf) -> EvalRow:
    if rec is None:
        return EvalRow(
            idx, gen, member, point.tolist(), None, None, None, None, False, False, None, [], None, None, None
        )
    return EvalRow(
        idx=idx,
        generation=gen,
        member=member,
        point=point.tolist(),
        spawn_t_s=[a.spawn_t_s for a in scen.agents],
        weighted=rec.weighted,
        robustness_m=rec.robustness_m,
        vr_robustness_m=rec.vr_robustness_m,
        collided=rec.collided,
        vr_collided=rec.vr_collided,
        verdict=conf.verdict,
        contacts=[c.to_json() for c in conf.contacts],
        trace_sha256=rec.trace_sha256(),
        batch_size=rec.batch_size,
        batch_row=rec.row,
    )


def write_counterexample(row: EvalRow, scen: Scenario, config: CampaignConfig, out_dir: Path, threads: int) -> Path:
    """The row's episode as a standalone scenario file; ``notes`` hold what ``replay`` checks (``threads``:
    the torch thread count it was simulated at)."""
    notes = {
        "falsification": {
            "campaign": asdict(config),
            "eval_idx": row.idx,
            "verdict": row.verdict,
            "contacts": row.contacts,
            "weighted_robustness": row.weighted,
            "robustness_m": row.robustness_m,
            "trace_sha256": row.trace_sha256,
            "batch_size": row.batch_size,
            "batch_row": row.batch_row,
            "torch_threads": threads,
            "torch": torch.__version__,
            "python_fcl": fcl_version(),
        }
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"ce_{row.idx:06d}.json"
    Scenario(scen.agents, density=scen.density, seed=scen.seed, notes=notes).save(path)
    return path


def counterexample_notes(scen: Scenario) -> dict | None:
    """The ``notes.falsification`` block ``write_counterexample`` wrote, or None when ``scen`` is no campaign's
    counterexample (no such block, or one without the trace digest a replay is checked against)."""
    notes = scen.notes.get("falsification")
    return notes if isinstance(notes, dict) and "trace_sha256" in notes else None


def run_campaign(
    config: CampaignConfig,
    base: Scenario,
    controller: Controller,
    cfg: SimConfig,
    out_dir: str | Path,
    progress: Callable[[int, list[EvalRow]], None] | None = None,
    backend=None,
    scorer: Scorer | None = None,
) -> dict:
    """Runs (or resumes) the campaign in ``out_dir``; returns its summary (also ``summary.json``).

    Args:
        progress: called after each generation with the simulated count and all rows so far.
        backend: where the episodes run (``falsification.backends``); None simulates them here with
            ``controller``. The caller closes a backend it passes.
        scorer: the divergence objective (``Scorer``); required by, and only used under, that objective.
            It runs here, after each generation's rollouts.
    """
    if config.objective == "divergence" and scorer is None:
        raise ValueError("the divergence objective needs a scorer")
    out = Path(out_dir)
    space = config.space(base, cfg)
    n_v, n_r = len(base.vehicles), len(base.robots)
    if backend is None:
        backend = LocalBackend(controller, cfg, n_v, n_r)
    versions = {"python_fcl": fcl_version(), "torch": torch.__version__, "torch_threads": backend.threads}
    t0 = time.perf_counter()
    with CampaignStore(out / DB_NAME) as store:
        store.bind(config.identity(base), versions)
        stored: dict[tuple[int, int], EvalRow] = {(r.generation, r.member): r for r in store.rows()}
        rows: list[EvalRow] = []
        sampler = make_sampler(config.sampler, space.dim, config.seed)
        simulated, gen, resumed = 0, 0, 0  # resumed: stored rows this run reads back instead of simulating
        next_idx = len(stored)  # rows are numbered in evaluation order
        while simulated < config.budget:
            points = sampler.ask(config.batch_size)
            kept, todo = [], []  # stored rows of this generation; (member, point, scenario) to evaluate
            for m, u in enumerate(points):
                if simulated >= config.budget:
                    break
                r = stored.get((gen, m))
                if r is None:
                    scen = space.scenario(u)
                    todo.append((m, u, scen))
                    simulated += scen is not None
                elif r.point != u.tolist():
                    raise CampaignError(
                        f"{store.path}: generation {gen} point {m} differs from the stored one;"
                        " the sampler or the library changed since this campaign ran"
                    )
                else:
                    kept.append(r)
                    simulated += r.valid
            valid = [t for t in todo if t[2] is not None]
            evaluated = backend.evaluate([t[2] for t in valid])
            done = dict(zip((t[0] for t in valid), evaluated, strict=True))
            scores = {}
            if config.objective == "divergence" and valid:
                got = scorer([t[2] for t in valid], [rc[0] for rc in evaluated])
                scores = dict(zip((t[0] for t in valid), got, strict=True))
            new = []
            for m, u, scen in todo:
                rec, conf = done.get(m, (None, None))
                row = _row(next_idx, gen, m, u, scen, rec, conf)
                if m in scores:
                    row = dataclasses.replace(row, divergence=float(scores[m][0]), states=list(scores[m][1]))
                new.append(row)
                next_idx += 1
            store.append(new)
            for r, (_, _, scen) in zip(new, todo, strict=True):
                if r.verdict in COUNTEREXAMPLE_VERDICTS:
                    write_counterexample(r, scen, config, out / "counterexamples", backend.threads)
            resumed += len(kept)
            gen_rows = sorted(kept + new, key=lambda r: r.member)
            rows.extend(gen_rows)
            if len(gen_rows) == len(points):  # a whole generation: the sampler learns from it
                values = np.array([_value(r, config.objective) for r in gen_rows])
                sampler.tell(points, values)
            gen += 1
            if progress:
                progress(simulated, rows)
    summary = summarize(rows, config, sampler.estimates_nominal)
    summary["versions"] = versions
    summary["resumed_rows"] = resumed
    summary["backend"] = backend.describe()
    summary["elapsed_s"] = time.perf_counter() - t0
    # This process's threads (the scorer's, and the episodes' on the local backend) and the episodes' own, which
    # differ on Ray actors.
    summary["threads"] = {
        "torch": torch.get_num_threads(),
        "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
        "episodes": backend.threads,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _value(row: EvalRow, objective: str) -> float:
    """What the sampler minimises: the weighted robustness, or minus the divergence; invalid points rank last."""
    if objective == "divergence":
        return math.inf if row.divergence is None else -row.divergence
    return math.inf if row.weighted is None else row.weighted


def summarize(rows: list[EvalRow], config: CampaignConfig, estimates_nominal: bool) -> dict:
    """Counts, the first falsification, the best episode, and (for the non-adaptive samplers) the
    failure probability under the nominal spawn-time distribution with a Clopper-Pearson 95% interval."""
    valid = [r for r in rows if r.valid]
    verdicts: dict[str, int] = {}
    for r in valid:
        verdicts[r.verdict] = verdicts.get(r.verdict, 0) + 1
    hits = [k for k, r in enumerate(valid) if r.verdict == "confirmed"]
    vr_hits = [k for k, r in enumerate(valid) if r.verdict == "confirmed" and r.vr_collided]
    best = min(valid, key=lambda r: r.weighted, default=None)
    out = {
        "config": asdict(config),
        "evaluations": len(rows),
        "simulated": len(valid),
        "invalid": len(rows) - len(valid),
        "verdicts": verdicts,
        "confirmed_collisions": len(hits),
        "confirmed_vehicle_robot": len(vr_hits),
        "first_confirmed_at": hits[0] + 1 if hits else None,
        "first_vehicle_robot_at": vr_hits[0] + 1 if vr_hits else None,
        "best": None
        if best is None
        else {
            "eval_idx": best.idx,
            "weighted": best.weighted,
            "robustness_m": best.robustness_m,
            "verdict": best.verdict,
        },
    }
    if config.objective == "divergence":
        out["divergence"] = divergence_summary(valid, estimates_nominal=estimates_nominal)
    if estimates_nominal:
        n = len(valid)
        for key, k in (("failure_probability", len(hits)), ("vehicle_robot_failure_probability", len(vr_hits))):
            lo, hi = clopper_pearson(k, n)
            out[key] = {"value": k / n if n else math.nan, "count": k, "of": n, "ci95": [lo, hi]}
    return out


UNSAFE_CLASSES = ("under-corrected", "wrong direction")
"""The classes (``dmps_verify.compare``) where DMPS's corrected action is unsafe and the MPC has a safe one."""


def divergence_summary(valid: list[EvalRow], top: int = 10, estimates_nominal: bool = False) -> dict:
    """The divergence objective's figures: per-episode values, the classes of all compared states, and the
    ``top`` states where DMPS's corrected action lies farthest from the MPC-optimal safe action.
    ``trace_identical`` counts the episodes with compared states whose states were found on a trace identical,
    bit for bit, to the one the campaign simulated (the scorer records each generation again).

    With ``estimates_nominal`` (a non-adaptive sampler), ``unsafe_correction_probability`` estimates, under the
    nominal spawn-time distribution, how likely an episode is to hold a compared state (one of the critical
    states the scorer solved the NMPC at) where DMPS's action is unsafe though a safe one exists
    (``UNSAFE_CLASSES``), with a Clopper-Pearson 95% interval. The episode is the unit: its states are not
    independent draws.
    """
    values = [r.divergence for r in valid if r.divergence is not None]
    states = [{"eval_idx": r.idx, **st} for r in valid for st in r.states]
    classes: dict[str, int] = {}
    for st in states:
        classes[st["classification"]] = classes.get(st["classification"], 0) + 1
    feasible = [st for st in states if st["safe_mpc"]]
    best = max((r for r in valid if r.divergence is not None), key=lambda r: r.divergence, default=None)
    out = {
        "episodes": len(values),
        "states": len(states),
        "mpc_feasible_states": len(feasible),
        "episodes_without_a_feasible_state": sum(not any(st["safe_mpc"] for st in r.states) for r in valid),
        "median_episode_divergence": float(np.median(values)) if values else None,
        "best": None if best is None else {"eval_idx": best.idx, "divergence": best.divergence},
        "classification": classes,
        "top_states": sorted(feasible, key=lambda st: -st["dmps_to_mpc"])[:top],
    }
    marked = [r for r in valid if r.states and all("trace_identical" in st for st in r.states)]
    if marked:  # campaigns before the mark have none
        out["trace_identical"] = {
            "episodes": sum(all(st["trace_identical"] for st in r.states) for r in marked),
            "of": len(marked),
        }
    if estimates_nominal:
        scored = [r for r in valid if r.divergence is not None]
        unsafe = [r.idx for r in scored if any(st["classification"] in UNSAFE_CLASSES for st in r.states)]
        lo, hi = clopper_pearson(len(unsafe), len(scored))
        out["unsafe_correction_probability"] = {
            "value": len(unsafe) / len(scored) if scored else math.nan,
            "count": len(unsafe),
            "of": len(scored),
            "ci95": [lo, hi],
            "eval_idx": unsafe,
        }
    return out


def repeat_summary(summaries: list[dict]) -> dict:
    """ARCH-COMP style figures over seeded runs of one sampler under one budget: the share of runs
    that found a confirmed collision, and the simulated episodes to the first one (mean and median
    over the runs that found one; None when none did)."""
    firsts = [s["first_confirmed_at"] for s in summaries if s["first_confirmed_at"] is not None]
    firsts_vr = [s["first_vehicle_robot_at"] for s in summaries if s["first_vehicle_robot_at"] is not None]
    return {
        "runs": len(summaries),
        "seeds": [s["config"]["seed"] for s in summaries],
        "budget": summaries[0]["config"]["budget"] if summaries else None,
        "falsified_runs": f"{len(firsts)}/{len(summaries)}",
        "vehicle_robot_falsified_runs": f"{len(firsts_vr)}/{len(summaries)}",
        "first_confirmed": [s["first_confirmed_at"] for s in summaries],
        "first_confirmed_mean": float(np.mean(firsts)) if firsts else None,
        "first_confirmed_median": float(np.median(firsts)) if firsts else None,
        "first_vehicle_robot": [s["first_vehicle_robot_at"] for s in summaries],
        "first_vehicle_robot_median": float(np.median(firsts_vr)) if firsts_vr else None,
        "best_weighted": [s["best"]["weighted"] if s["best"] else math.inf for s in summaries],
    }
