"""Does DMPS's correction brake once it starts from the effective acceleration? An evaluation-only test.

    .venv/bin/python scripts/effective_action_eval.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S] [--effective-only]
        [--name latest] [--alpha A] [--accel-only]
        [--robot-alpha A]

At top speed any positive acceleration command moves the agent exactly as zero acceleration does (the
dynamics clamp the speed), and at standstill any braking command as zero; under the held-action model the
same holds over the whole horizon. There the simulator's cost is flat in the command, and the learned
critic's dC/da at a saturated command is noise: the gradient step cannot find the brake. This replaces the
nominal acceleration by its effective value, ``clip(a, -v / dt, (v_max - v) / dt)``
(``dmps_verify.train.effective_action``), before the correction (the motion is unchanged), and reports the
validation figures as ``eval_by_class.py`` does, with and without it. A diagnostic for docs/RESULTS.md. A policy
trained with ``effective_nominal`` does this itself (``LoadedPolicy.executed_nominal``), so for it both runs agree.
"""

import dataclasses

from diag_args import checkpoint_parser, override_alpha

from dmps_verify.policies import load_policy
from dmps_verify.simulate import run_episodes, scenarios_for

parser = checkpoint_parser(__doc__)
parser.add_argument("--effective-only", action="store_true", help="skip the run as shipped (half the time)")
parser.add_argument("--name", default="final", help="checkpoint name in the folder (latest: a run on its way)")
parser.add_argument("--alpha", type=float, default=None, help="override the correction's step size")
parser.add_argument("--accel-only", action="store_true", help="the correction moves the acceleration only")
parser.add_argument("--robot-alpha", type=float, default=None, help="the robots' step size (default: alpha)")
opt = parser.parse_args()
pol = load_policy(opt.folder, opt.name)
override_alpha(pol, opt.alpha)
cfg = pol.cfg
# The step per component, as training's TrainArgs.vehicle_steer_step and robot_step set it
# (LoadedPolicy.correction_mask); either option overrides what the checkpoint trained with.
steps = {}
if opt.accel_only:
    steps["vehicle_steer_step"] = 0.0
if opt.robot_alpha is not None:
    steps["robot_step"] = opt.robot_alpha / pol.agents.dmps.cfg.alpha
pol = dataclasses.replace(pol, args=dataclasses.replace(pol.args, **steps))

effective = dataclasses.replace(pol, args=dataclasses.replace(pol.args, effective_nominal=True))
"""The same weights, with the clip of ``LoadedPolicy.executed_nominal`` before the correction."""

runs = (("as shipped", pol), ("effective nominal", effective))
for label, controller in runs[1:] if opt.effective_only else runs:
    res = run_episodes(scenarios_for(opt.density, opt.episodes, opt.seed0), controller, cfg)
    m, o = res.metrics, res.outcomes
    rate = {k: m[f"{k}_collision_rate"]["value"] for k in ("vr", "vv", "rr")}
    pct = lambda x, mask: 100 * int((x & mask).sum()) / max(int(mask.sum()), 1)  # noqa: E731
    shares = [
        f"{name} finish {pct(o.finished, mask):.1f}% collide {pct(o.collided, mask):.1f}% "
        f"off road {pct(o.offroad, mask):.1f}%"
        for name, mask in (("vehicles", o.is_vehicle & o.spawned), ("robots", ~o.is_vehicle & o.spawned))
    ]
    figures = (
        f"collisions {m['collision_rate']['value']:.1f}% (vr {rate['vr']:.1f} vv {rate['vv']:.1f} rr {rate['rr']:.1f})"
    )
    print(
        f"{opt.folder} {label} (alpha {pol.agents.dmps.cfg.alpha:g}{', accel only' if opt.accel_only else ''}"
        f"{'' if opt.robot_alpha is None else f', robots {opt.robot_alpha:g}'}): "
        f"{figures}, success {m['success_rate']['value']:.1f}%, "
        f"delay {m['avg_delay_s']['value']:.2f} s; " + "; ".join(shares)
    )
