"""Per-class outcomes of one checkpoint: the share of vehicles and of robots that finish, collide,
time out or leave the road, on the evaluation scenarios (seeds from 10,000,000, deterministic).

    .venv/bin/python scripts/eval_by_class.py CHECKPOINT_DIR DENSITY EPISODES [final|latest]

The loaded policy's vehicle-slot count is set to DENSITY's (the actors are shared per class), so a
model trained at one density can be run at another. A diagnostic for docs/RESULTS.md.
"""

import sys

from dmps_verify.evaluate import EVAL_SEED0
from dmps_verify.policies import load_policy
from dmps_verify.simulate import run_episodes, scenarios_for
from sim.scenario import DENSITIES

folder, density, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
pol = load_policy(folder, sys.argv[4] if len(sys.argv) > 4 else "final")
pol.n_vehicles = DENSITIES[density][0]
res = run_episodes(scenarios_for(density, n, EVAL_SEED0), pol, pol.cfg)
o, m = res.outcomes, res.metrics
rate = {k: m[f"{k}_collision_rate"]["value"] for k in ("vr", "vv", "rr")}
print(
    f"{folder} {density}: collisions {m['collision_rate']['value']:.1f}% (vr {rate['vr']:.1f} vv {rate['vv']:.1f} "
    f"rr {rate['rr']:.1f}), success {m['success_rate']['value']:.1f}%, delay {m['avg_delay_s']['value']:.2f} s"
)
for name, mask in (("vehicles", o.is_vehicle & o.spawned), ("robots", ~o.is_vehicle & o.spawned)):
    total = max(int(mask.sum()), 1)
    share = {
        "finish": (o.finished & mask).sum(),
        "collide": (o.collided & mask).sum(),
        "time out": (mask & ~o.finished & ~o.collided & ~o.offroad).sum(),
        "off road": (o.offroad & mask).sum(),
    }
    parts = ", ".join(f"{k} {100 * v / total:.1f}%" for k, v in share.items())
    print(f"  {name} ({int(mask.sum())} spawned): {parts}")
