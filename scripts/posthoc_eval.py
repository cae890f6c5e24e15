"""Validation figures of a shipped DMPS checkpoint with a refitted safety model for one class only.

    .venv/bin/python scripts/posthoc_eval.py CHECKPOINT_DIR REFIT_DIR DENSITY EPISODES [--seed0 S]
        [--refit-for robots|vehicles|both]

REFIT_DIR is ``critic_posthoc.py``'s output for CHECKPOINT_DIR: the same actor, the DMPS model fitted again on
held-action targets. Each agent's correction depends only on its own observation and the model, so running the
policy once with each model and taking one class's actions from each is the same as a per-class model. Prints
the figures of ``eval_by_class.py``. A diagnostic for docs/RESULTS.md.
"""

import torch
from diag_args import checkpoint_parser, report_by_class

from dmps_verify.policies import load_policy
from dmps_verify.simulate import run_episodes, scenarios_for

parser = checkpoint_parser(__doc__)
parser.add_argument("refit")
parser.add_argument("--refit-for", choices=("robots", "vehicles", "both"), default="robots")
opt = parser.parse_args()
pol = load_policy(opt.folder)
refit = load_policy(opt.refit)
for (k, a), (_, b) in zip(pol.agents.state_dict().items(), refit.agents.state_dict().items(), strict=True):
    if not k.startswith("dmps."):
        assert torch.equal(a, b), f"{opt.refit} is not a refit of {opt.folder}: {k} differs"


def hybrid(batch, state, obs):
    a = pol(batch, state, obs)
    b = refit(batch, state, obs)  # the same actor (checked above) with the refitted model
    take_refit = {"robots": ~batch.is_vehicle, "vehicles": batch.is_vehicle}.get(opt.refit_for)
    return b if take_refit is None else torch.where(take_refit[None, :, None], b, a)


res = run_episodes(scenarios_for(opt.density, opt.episodes, opt.seed0), hybrid, pol.cfg)
report_by_class(f"{opt.folder} + {opt.refit} for {opt.refit_for} {opt.density} (seeds from {opt.seed0})", res)
