"""Saves the confirmed trace of a campaign's counterexample as a recording (``dmps_verify.recordings``), so that
tests and comparisons see the state FCL confirmed on any CPU, not a replay that drifted from it.

Usage: ``python scripts/save_recording.py CHECKPOINT CE_FILE OUT_DIR [T_S ...]``. The counterexample is replayed
at its campaign's batch layout (``compare.record_counterexample``); the recording is written only where the replay
gives the trace digest the file stores, and is named after the file. It keeps every step's poses and status codes,
and the scenes, observations and nominal actions from the first to the last time T_S given (all steps without).
"""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

from dmps_verify import compare as cmp
from dmps_verify.policies import load_policy
from dmps_verify.recordings import save_recording
from sim.scenario import Scenario


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    ckpt, ce, out = sys.argv[1:4]
    rec, layout = cmp.record_counterexample(Scenario.load(ce), load_policy(ckpt))
    if layout is None or not layout["identical"]:
        sys.exit(f"{ce}: the replay on this machine ({cpu_model()}) is not the confirmed trace; nothing written")
    dt_s = rec.cfg.dt_s
    ts = sorted(int(round(float(t_s) / dt_s)) for t_s in sys.argv[4:])
    steps = range(ts[0], ts[-1] + 1) if ts else None
    info = {"source": ce, "checkpoint": ckpt, "layout": layout, "cpu": cpu_model(), "steps": len(rec.scenes)}
    path = save_recording(rec, out, Path(ce).stem, steps, info)
    print(json.dumps({"written": str(path), "bytes": path.stat().st_size, **info}))


if __name__ == "__main__":
    main()
