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

from diag_args import checkpoint_parser, override_alpha, report_by_class

from dmps_verify.policies import load_policy
from dmps_verify.simulate import run_episodes, scenarios_for

parser = checkpoint_parser(__doc__)
parser.add_argument("--name", default="final")
parser.add_argument("--alpha", type=float, default=None)
opt = parser.parse_args()

pol = load_policy(opt.folder, opt.name)
override_alpha(pol, opt.alpha)
res = run_episodes(scenarios_for(opt.density, opt.episodes, opt.seed0), pol, pol.cfg)
report_by_class(f"{opt.folder} {opt.density} (seeds from {opt.seed0})", res)
