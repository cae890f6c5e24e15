"""Where IPOPT and Fatrop disagree on a compared state: each solver's safe continuation after DMPS's action (and
after the nominal one), with every start's status, and its multi-start MPC-optimal action, all re-checked with FCL.

Usage: ``python scripts/solver_disagreement.py [--recordings DIR] CHECKPOINT CE_FILE:T:AGENT [CE_FILE:T:AGENT ...]``:
a counterexample file of a campaign (recorded at its batch layout, ``compare.record_counterexample``), the time in s
and the agent. With ``--recordings``, the confirmed trace saved under the file's name in DIR
(``scripts/save_recording.py``) is read instead, so the state is the confirmed one on any CPU.
Prints one JSON object per state. A continuation counts as safe only where a solver returned a solution that the
exact model re-checks (``NMPCConfig.feasibility_tol``); ``fcl_clean`` adds FCL on exact boxes against the replayed
obstacles. A solver that finds none proves nothing: that is the asymmetry this script looks at.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from controllers.dmps import correct
from controllers.nmpc import NMPCConfig, default_starts, realisable, safe_continuation, solve_multistart
from dmps_verify import compare as cmp
from dmps_verify.policies import load_policy
from dmps_verify.recordings import load_recording
from sim.scenario import Scenario


def result(res) -> dict:
    return {
        "feasible": res.feasible,
        "fcl_clean": res.fcl_clean,
        "objective": None if not res.feasible else round(res.objective, 9),
        "first_action": None if res.action is None else [round(float(x), 6) for x in res.action],
        "starts": {s.name: [s.status, s.feasible, round(s.max_violation, 6)] for s in res.starts},
    }


def state_report(policy, ce: str, t_s: float, agent: int, recordings: str | None = None) -> dict:
    scen = Scenario.load(ce)
    if recordings is None:
        rec, layout = cmp.record_counterexample(scen, policy)
        identical = bool(layout and layout["identical"])
    else:
        rec, _ = load_recording(recordings, Path(ce).stem, policy.cfg)
        identical = rec.trace_sha256() == scen.notes["falsification"]["trace_sha256"]
    t = int(round(t_s / rec.cfg.dt_s))
    scene = rec.scenes[t]
    veh = bool(scene.is_vehicle[agent])
    mask = policy.correction_mask(torch.as_tensor(veh), rec.low[agent], rec.high[agent])
    a_n = rec.nominal[t][agent]
    a_d = correct(policy.agents.dmps, rec.obs[t][agent][None], a_n[None], mask).corrected[0].double().numpy()
    a_n = a_n.double().numpy()
    out = {"file": ce, "t_s": t_s, "agent": agent, "vehicle": veh, "trace_identical": identical}
    out["trace"] = "replayed" if recordings is None else "saved"
    for solver in ("ipopt", "fatrop"):
        cfg = NMPCConfig(solver=solver)
        p = cmp._mpc_problem(rec, t, agent, a_n, cfg)
        after_d = safe_continuation(p, np.clip(realisable(p, a_d), -1, 1), cfg, fcl=True)
        after_n = safe_continuation(p, np.clip(realisable(p, a_n), -1, 1), cfg, fcl=True)
        mpc = solve_multistart(p, cfg, default_starts(p, cfg, {"dmps": a_d}))
        out[solver] = {"after_dmps": result(after_d), "after_nominal": result(after_n), "mpc": result(mpc)}
    return out


def main() -> None:
    args = sys.argv[1:]
    recordings = None
    if args[:1] == ["--recordings"] and len(args) > 1:
        recordings, args = args[1], args[2:]
    if len(args) < 2:
        sys.exit(__doc__)
    policy = load_policy(args[0])
    for arg in args[1:]:
        ce, t_s, agent = arg.rsplit(":", 2)
        print(json.dumps(state_report(policy, ce, float(t_s), int(agent), recordings)), flush=True)


if __name__ == "__main__":
    main()
