"""Were a divergence campaign's states found on the trace the campaign simulated?

Usage: ``OMP_NUM_THREADS=1 python scripts/trace_agreement.py CAMPAIGN_DIR CHECKPOINT [--all]``, at the torch
thread count the campaign ran at (its summary.json ``versions.torch_threads``), for a campaign on the local
backend. The divergence scorer records every episode again, alone (a batch of one), to find its critical
states, while the campaign simulated it in a batch whose matrix products can round differently. Campaigns run
since the scorer marks its states (``trace_identical``) say so themselves; for older ones this script
re-records each scored episode (every episode with ``--all``) alone and compares its digest with the one the
campaign stored. It first simulates each generation again as the campaign batched it, to check that the stored
traces still come out. For a trace that differs it prints the first step it differs at, the largest pose
difference, and whether the status codes agree.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

from dmps_verify.compare import record_episode
from dmps_verify.falsify import base_scenario, choose_controller
from falsification.campaign import DB_NAME, CampaignConfig
from falsification.rollout import rollout
from falsification.store import CampaignStore


def main() -> None:
    camp, ckpt = Path(sys.argv[1]), sys.argv[2]
    every = "--all" in sys.argv[3:]
    summary = json.loads((camp / "summary.json").read_text())
    names = {f.name for f in dataclasses.fields(CampaignConfig)}
    config = CampaignConfig(**{k: v for k, v in summary["config"].items() if k in names})
    # the episodes' threads (the backend's) and the scorer's (this process's, in later summaries)
    threads = {summary["versions"]["torch_threads"], summary.get("threads", {}).get("torch", torch.get_num_threads())}
    if threads != {torch.get_num_threads()}:
        raise SystemExit(f"run at the campaign's torch threads ({sorted(threads)}), not {torch.get_num_threads()}")
    choice = choose_controller("policy", ckpt)
    if choice.identity != config.controller:
        raise SystemExit(f"{ckpt} is {choice.identity[:24]}, the campaign ran {config.controller[:24]}")
    base = base_scenario(config.scenario, config.base_seed)
    space = config.space(base, choice.cfg)
    counts = (len(base.vehicles), len(base.robots))
    with CampaignStore(camp / DB_NAME) as store:
        stored = [r for r in store.rows() if r.valid]
    generations: dict[int, list] = {}
    for r in stored:
        generations.setdefault(r.generation, []).append(r)
    same, differ, worst, status_differ = 0, [], 0.0, []
    for gen in sorted(generations):
        batch = sorted(generations[gen], key=lambda r: r.member)  # the campaign's batch: its valid points in order
        scens = [space.scenario(np.asarray(r.point)) for r in batch]
        # the campaign's traces again, in its own batch, to say how far apart the two are
        refs = rollout(scens, choice.controller, choice.cfg, *counts)
        for k, (r, scen, ref) in enumerate(zip(batch, scens, refs, strict=True)):
            if (r.batch_size, r.batch_row) != (len(batch), k) or ref.trace_sha256() != r.trace_sha256:
                raise SystemExit(f"eval {r.idx}: its generation's batch no longer gives the stored trace")
            if not (every or r.states):
                continue
            rec = record_episode(scen, choice.controller)
            if rec.trace_sha256() == r.trace_sha256:
                same += 1
                continue
            t = min(len(ref.poses), len(rec.poses))
            diff = np.abs(ref.poses[:t].astype(np.float64) - rec.poses[:t]).max(axis=(1, 2))
            first = int(np.argmax(diff > 0)) if diff.any() else t
            status_same = len(ref.status) == len(rec.status) and bool((ref.status == rec.status).all())
            differ.append(r.idx)
            if not status_same:
                status_differ.append(r.idx)
            worst = max(worst, float(diff.max()))
            print(
                f"eval {r.idx}: differs from step {first}, largest pose difference {diff.max():.3g} m, "
                f"steps {len(rec.poses)} against {len(ref.poses)}, status codes {'equal' if status_same else 'differ'}",
                flush=True,
            )
    n = same + len(differ)
    print(f"{camp}: {same}/{n} episodes re-recorded alone give the campaign's trace bit for bit; {len(differ)} differ")
    print(f"largest pose difference over those that differ: {worst:.3g} m; status codes differ in {status_differ}")


if __name__ == "__main__":
    main()
