"""Per-class outcomes of one checkpoint: the share of vehicles and of robots that finish, collide,
time out or leave the road (deterministic policy).

    .venv/bin/python scripts/eval_by_class.py CHECKPOINT_DIR DENSITY EPISODES [--name final|latest]
        [--seed0 S] [--alpha A]

Scenarios come from the validation seeds (20,000,000 on) by default, so that choosing a training
setting does not look at the evaluation set (``--seed0 10000000`` is the evaluation set of
``dmps-verify evaluate``). A policy takes its vehicle/robot slot split from the batch (the actors are
shared per class), so a model trained at one density can be run at another. ``--alpha`` overrides a
DMPS model's correction step size. A diagnostic for docs/RESULTS.md.
"""

from diag_args import checkpoint_parser, override_alpha

from dmps_verify.policies import load_policy
from dmps_verify.simulate import run_episodes, scenarios_for

parser = checkpoint_parser(__doc__)
parser.add_argument("--name", default="final")
parser.add_argument("--alpha", type=float, default=None)
opt = parser.parse_args()

pol = load_policy(opt.folder, opt.name)
override_alpha(pol, opt.alpha)
res = run_episodes(scenarios_for(opt.density, opt.episodes, opt.seed0), pol, pol.cfg)
o, m = res.outcomes, res.metrics
rate = {k: m[f"{k}_collision_rate"]["value"] for k in ("vr", "vv", "rr")}
print(
    f"{opt.folder} {opt.density} (seeds from {opt.seed0}): collisions {m['collision_rate']['value']:.1f}% "
    f"(vr {rate['vr']:.1f} vv {rate['vv']:.1f} rr {rate['rr']:.1f}), success {m['success_rate']['value']:.1f}%, "
    f"delay {m['avg_delay_s']['value']:.2f} s"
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
