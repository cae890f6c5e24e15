"""``dmps-verify falsify`` and ``dmps-verify replay``: campaigns against a controller, their plot,
and the re-simulation of a counterexample file to its identical trace."""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from dmps_verify.evaluate import code_fingerprint, import_closure, sources_digest
from dmps_verify.simulate import make_controller
from falsification.campaign import counterexample_notes
from falsification.confirm import Confirmation, confirm
from falsification.rollout import EpisodeRecord, replay_layout, torch_threads
from falsification.store import EvalRow
from sim.config import SimConfig
from sim.scenario import DENSITIES, Scenario, ScenarioError, generate


@dataclass(frozen=True)
class ControllerChoice:
    """A controller with the name that identifies it in a campaign (a checkpoint by its sha256)."""

    controller: object
    cfg: SimConfig
    identity: str


def policy_identity(policy) -> str:
    """The name a trained policy has in a campaign: its variant and checkpoint sha256."""
    return f"{policy.variant}:{policy.sha256}"


def choose_controller(name: str, checkpoint: str | None) -> ControllerChoice:
    """Builds the controller the CLI names; trained policies bring their own SimConfig."""
    cfg = SimConfig()
    ctl = make_controller(name, cfg, checkpoint)
    if not hasattr(ctl, "args"):
        return ControllerChoice(ctl, cfg, name)
    return ControllerChoice(ctl, ctl.cfg, policy_identity(ctl))


def build_controller(name: str, checkpoint: str | None) -> tuple:
    """``(controller, SimConfig)`` of ``choose_controller``: the factory a Ray worker builds its own from."""
    choice = choose_controller(name, checkpoint)
    return choice.controller, choice.cfg


def make_backend(kind: str, choice: ControllerChoice, name: str, checkpoint: str | None, base: Scenario, **ray_kw):
    """The campaign backend the CLI names: ``local`` (this process, ``choice``'s controller) or ``ray``."""
    from falsification.backends import LocalBackend, RayBackend

    n_v, n_r = len(base.vehicles), len(base.robots)
    if kind == "local":
        return LocalBackend(choice.controller, choice.cfg, n_v, n_r)
    if kind == "ray":
        return RayBackend(functools.partial(build_controller, name, checkpoint), n_v, n_r, **ray_kw)
    raise ValueError(f"backend must be local or ray, got {kind!r}")


def campaign_sources() -> list[Path]:
    """The sources a campaign's stored rows depend on besides its identity: the falsification package, the
    campaign driver of this module and the comparison the divergence objective runs, with everything of
    the project they import (``import_closure``; the NMPC among them)."""
    root = Path(__file__).resolve().parent.parent
    here = Path(__file__).resolve()
    return import_closure([*sorted((root / "falsification").glob("*.py")), here, root / "dmps_verify" / "compare.py"])


def campaign_fingerprint() -> str:
    """sha256 over the evaluation's code fingerprint and ``sources_digest`` of ``campaign_sources``."""
    h = hashlib.sha256(code_fingerprint().encode())
    h.update(sources_digest(campaign_sources()).encode())
    return h.hexdigest()


def base_scenario(spec: str, base_seed: int) -> Scenario:
    """A density generated from ``base_seed``, or a scenario file."""
    return generate(spec, base_seed) if spec in DENSITIES else Scenario.load(spec)


def campaign_plot(rows: list[EvalRow], path: str | Path, title: str) -> Path:
    """Weighted robustness of every simulated episode in evaluation order, the best so far, and the
    confirmed collisions, vehicle-robot ones marked apart."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    valid = [r for r in rows if r.valid]
    x = np.arange(1, len(valid) + 1)
    w = np.array([r.weighted for r in valid])
    scored = any(r.divergence is not None for r in valid)
    if scored:
        fig, (ax, ax_d) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    else:
        fig, ax = plt.subplots(figsize=(8, 4.2))
    ax.scatter(x, w, s=6, c="0.6", label="episode")
    hit = np.array([r.verdict == "confirmed" for r in valid])
    vr = np.array([r.verdict == "confirmed" and r.vr_collided for r in valid])
    swept = np.array([r.verdict == "swept" for r in valid])
    ax.scatter(x[hit & ~vr], w[hit & ~vr], s=10, c="tab:orange", label="FCL-confirmed collision")
    ax.scatter(x[vr], w[vr], s=12, c="tab:red", label="... vehicle-robot")
    if swept.any():
        ax.scatter(x[swept], w[swept], s=14, marker="x", c="tab:purple", label="swept contact only")
    ax.plot(x, np.minimum.accumulate(w), c="k", lw=1.2, drawstyle="steps-post", label="best so far")
    ax.axhline(0.0, c="k", lw=0.6, ls=":")
    ax.set_ylabel("weighted robustness  min d / d_safe")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    if scored:
        d = np.array([np.nan if r.divergence is None else r.divergence for r in valid])
        unsafe = np.array([any(st["safe_mpc"] and not st["safe_dmps"] for st in r.states) for r in valid])
        ax_d.scatter(x[~unsafe], d[~unsafe], s=8, c="tab:blue", label="episode (DMPS safe at every state)")
        ax_d.scatter(
            x[unsafe], d[unsafe], s=14, marker="^", c="tab:red", label="DMPS unsafe where a safe action exists"
        )
        best = np.fmax.accumulate(np.nan_to_num(d, nan=0.0))
        ax_d.plot(x, best, c="k", lw=1.2, drawstyle="steps-post", label="best so far")
        ax_d.set_ylabel("divergence  max ||a_d - a*|| (normalised)")
        ax_d.legend(fontsize=8, loc="upper left")
        ax_d.set_xlabel("simulated episodes")
    else:
        ax.set_xlabel("simulated episodes")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def replay_record(path: str | Path, choice: ControllerChoice) -> tuple[EpisodeRecord, Confirmation, dict]:
    """Re-simulates a counterexample file at its recorded batch layout and torch thread count, and
    re-checks it with FCL: the replayed episode, its confirmation and the file's ``notes.falsification``.

    Raises ScenarioError when the file is no counterexample or names another controller."""
    scen = Scenario.load(path)
    notes = counterexample_notes(scen)
    if notes is None:
        raise ScenarioError("notes.falsification", "missing: this scenario file is not a campaign's counterexample")
    recorded = notes["campaign"].get("controller", "")
    if recorded != choice.identity:
        raise ScenarioError(
            "notes.falsification.campaign.controller",
            f"the counterexample was found with {recorded!r}, not {choice.identity!r}",
        )
    with torch_threads(int(notes.get("torch_threads", torch.get_num_threads()))):
        rec = replay_layout(
            scen,
            choice.controller,
            choice.cfg,
            len(scen.vehicles),
            len(scen.robots),
            int(notes["batch_size"]),
            int(notes["batch_row"]),
        )
    return rec, confirm(rec), notes


def replay_report(path: str | Path, rec: EpisodeRecord, conf: Confirmation, notes: dict) -> dict:
    """What ``dmps-verify replay`` prints of ``replay_record``'s answer: the recorded and replayed trace digests
    and verdicts; ``identical`` is the verdict."""
    digest = rec.trace_sha256()
    return {
        "file": str(path),
        "recorded_sha256": notes["trace_sha256"],
        "replayed_sha256": digest,
        "recorded_verdict": notes["verdict"],
        "replayed_verdict": conf.verdict,
        "contacts": [c.to_json() for c in conf.contacts],
        "weighted_robustness": rec.weighted,
        "identical": digest == notes["trace_sha256"] and conf.verdict == notes["verdict"],
    }


def divergence_stage(
    rows: list[EvalRow],
    space,
    policy,
    episodes: int,
    max_states: int,
    out: str | Path,
    progress=None,
    nmpc_solver: str = "ipopt",
    wide_search: bool = False,
) -> dict:
    """The second stage of the divergence search (DESIGN.md section 9): the campaign's cheap rollouts
    ranked the episodes by weighted robustness; over the ``episodes`` most critical of them, the
    critical and pre-collision states (``dmps_verify.compare``) are compared with the MPC-optimal
    safe action (multi-start NMPC through ``nmpc_solver``, ``NMPCConfig.solver``, with its second pass under
    ``wide_search``, ``NMPCConfig.wide_search``), ``max_states`` states in all.

    Writes ``sweep.csv``, ``sweep_summary.png`` and ``sweep_summary.json`` to ``out``; the summary
    adds the campaign rows the episodes came from and the states where DMPS lies farthest from the MPC.
    """
    from dmps_verify import compare as cmp

    ranked = sorted((r for r in rows if r.valid), key=lambda r: (r.weighted, r.idx))[:episodes]
    scenarios = [space.scenario(np.asarray(r.point)) for r in ranked]
    labels = [r.idx for r in ranked]
    nmpc = cmp.NMPCConfig(solver=nmpc_solver, wide_search=wide_search)
    states, found = cmp.sweep(scenarios, labels, policy, max_states, progress, nmpc=nmpc)
    out = Path(out)
    summary = cmp.write_sweep(states, out)
    feasible = [s for s in states if s["safe_mpc"]]
    farthest = sorted(feasible, key=lambda s: -s["dmps_to_mpc"])[:5]
    summary.update(
        {
            "episodes": [
                {"eval_idx": r.idx, "weighted": r.weighted, "verdict": r.verdict, **_identical(f, r.trace_sha256)}
                for r, f in zip(ranked, found, strict=True)
            ],
            "farthest": [
                {k: s[k] for k in ("episode", "t_s", "agent", "kind", "classification", "dmps_to_mpc", "cbf_to_mpc")}
                for s in farthest
            ],
        }
    )
    (out / "sweep_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _identical(found: dict, campaign_sha256: str | None) -> dict:
    """An episode's counts from ``compare.sweep`` with its trace digest replaced by whether it equals the
    campaign's (None where the campaign stored none)."""
    out = {k: v for k, v in found.items() if k != "trace_sha256"}
    out["trace_identical"] = None if campaign_sha256 is None else found["trace_sha256"] == campaign_sha256
    return out


def divergence_scorer(
    policy,
    states_per_episode: int,
    progress: Callable[[int], None] | None = None,
    nmpc_solver: str = "ipopt",
    wide_search: bool = False,
):
    """The divergence objective of a campaign (``falsification.campaign.Scorer``), two-stage as DESIGN.md
    section 9 says: each episode is recorded again under ``policy`` (its observations and nominal actions),
    its critical and pre-collision states found (``dmps_verify.compare``), and the NMPC solved at
    ``states_per_episode`` of them only. An episode scores the largest ||a_d - a*|| over its states where the
    MPC finds a safe action, 0 when it has none; ``progress`` gets the states compared so far; ``nmpc_solver``
    and ``wide_search`` are ``NMPCConfig.solver`` and ``NMPCConfig.wide_search``.

    The generation's episodes are recorded as one batch laid out as the local backend's rollout, so that their
    states lie on the very traces FCL confirmed: a batch of one can round the policy's matrix products
    differently in the last bits (on the shipped campaigns, recorded alone, most episodes drifted by
    micrometres and two of 480 by centimetres to metres: docs/RESULTS.md). Each state carries
    ``trace_identical``: whether its recorded trace equals the campaign's, bit for bit
    (``EpisodeRecord.trace_sha256``). It can differ where the episodes ran elsewhere (Ray)."""
    from dmps_verify import compare as cmp

    done = [0]
    nmpc = cmp.NMPCConfig(solver=nmpc_solver, wide_search=wide_search)

    def score(scenarios: list[Scenario], records: list) -> list[tuple[float, list[dict]]]:
        out = []
        recordings = cmp.record_episodes(scenarios, policy) if scenarios else []
        for scen, rec, record in zip(scenarios, recordings, records, strict=True):
            rows, found = cmp.sweep([scen], [0], policy, states_per_episode, recordings=[rec], nmpc=nmpc)
            same = found[0]["trace_sha256"] == record.trace_sha256()
            for r in rows:
                r.pop("episode")
                r["trace_identical"] = same
            done[0] += len(rows)
            if progress:
                progress(done[0])
            feasible = [r["dmps_to_mpc"] for r in rows if r["safe_mpc"]]
            out.append((max(feasible, default=0.0), rows))
        return out

    return score


def export_rows(rows: list[EvalRow], path: str | Path) -> Path:
    """Every evaluation's scores and verdict (not its point) as one JSON file, for notebooks and plots."""
    keys = ("idx", "generation", "member", "weighted", "robustness_m", "vr_robustness_m", "collided", "vr_collided")
    doc = {
        "fields": [*keys, "verdict", "divergence"],
        "rows": [[getattr(r, k) for k in keys] + [r.verdict, r.divergence] for r in rows],
    }
    path = Path(path)
    path.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    return path


def bench_scenarios(base: Scenario, cfg: SimConfig, episodes: int) -> list[Scenario]:
    """The first ``episodes`` valid points of a uniform campaign (sampler seed 0) over ``base``'s spawn times, as
    scenarios: the episodes ``bench falsify`` times."""
    from falsification.samplers import UniformSampler
    from falsification.space import SpawnSpace

    space = SpawnSpace(base, vehicle=cfg.vehicle, robot=cfg.robot)
    sampler = UniformSampler(space.dim, 0)
    scenarios: list[Scenario] = []
    while len(scenarios) < episodes:
        scenarios += [s for s in (space.scenario(u) for u in sampler.ask(episodes)) if s is not None]
    return scenarios[:episodes]


def bench_falsify(
    episodes: int = 32, repeats: int = 3, base_seed: int = 0, progress=None, ray_workers: int = 0
) -> dict:
    """Per-episode cost of the two parts of a campaign generation, against the shipped DMPS-MAPPO: the batched
    rollout (simulator, policy, robustness) of ``episodes`` dense episodes at the first uniform points of the
    campaign's search space, and FCL's confirmation of each. Medians over ``repeats`` timed repeats, after
    one untimed warm-up repeat.

    With ``ray_workers`` > 0 each repeat also evaluates the same episodes on that many Ray actors
    (``falsification.backends.RayBackend``, this process's torch threads shared out among them, at least one
    each), right after the local pass, so that ``ray.speedup`` (the median over repeats of the local seconds
    over Ray's) compares the two under the same load."""
    import statistics
    import time

    from falsification.rollout import rollout

    choice = choose_controller("policy", None)
    base = generate("dense", base_seed)
    scenarios = bench_scenarios(base, choice.cfg, episodes)
    ray_backend = None
    if ray_workers > 0:
        threads = max(1, torch.get_num_threads() // ray_workers)
        ray_backend = make_backend("ray", choice, "policy", None, base, workers=ray_workers, threads=threads)
    times: dict[str, list[float]] = {"rollout_s_per_episode": [], "confirm_s_per_episode": []}
    if ray_backend is not None:
        times["ray_s_per_episode"] = []
    try:
        for rep in range(repeats + 1):
            t0 = time.perf_counter()
            recs = rollout(scenarios, choice.controller, choice.cfg, len(base.vehicles), len(base.robots))
            t1 = time.perf_counter()
            for rec in recs:
                confirm(rec)
            t2 = time.perf_counter()
            msg = f"repeat {rep}/{repeats}: rollout {t1 - t0:.1f} s, confirm {t2 - t1:.1f} s"
            if ray_backend is not None:
                got = ray_backend.evaluate(scenarios)
                t3 = time.perf_counter()
                if len(got) != episodes:
                    raise RuntimeError(f"the Ray backend returned {len(got)} of {episodes} episodes")
                msg += f", Ray {t3 - t2:.1f} s"
            if rep:  # the first repeat warms up (and starts the actors' controllers)
                times["rollout_s_per_episode"].append((t1 - t0) / episodes)
                times["confirm_s_per_episode"].append((t2 - t1) / episodes)
                if ray_backend is not None:
                    times["ray_s_per_episode"].append((t3 - t2) / episodes)
            if progress:
                progress(msg)
    finally:
        if ray_backend is not None:
            ray_backend.close()
    out = {k: statistics.median(v) for k, v in times.items() if k != "ray_s_per_episode"}
    out["episodes_per_s"] = 1.0 / (out["rollout_s_per_episode"] + out["confirm_s_per_episode"])
    out["confirm_share"] = out["confirm_s_per_episode"] / (out["rollout_s_per_episode"] + out["confirm_s_per_episode"])
    out.update({"episodes": episodes, "repeats": repeats, "torch_threads": torch.get_num_threads(), "samples": times})
    if ray_backend is not None:
        local = [r + c for r, c in zip(times["rollout_s_per_episode"], times["confirm_s_per_episode"], strict=True)]
        ray_s = statistics.median(times["ray_s_per_episode"])
        out["ray"] = {
            **ray_backend.describe(),
            "s_per_episode": ray_s,
            "episodes_per_s": 1.0 / ray_s,
            "speedup": statistics.median(lo / ra for lo, ra in zip(local, times["ray_s_per_episode"], strict=True)),
        }
    return out
