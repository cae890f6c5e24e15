"""The size of the uncentred team credit under a checkpoint: the scene's mean progress term per acting
agent-step (what ``TrainArgs.team_progress = 1`` adds to each agent's reward), beside the time penalty.

    .venv/bin/python scripts/team_credit_scale.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S]

Scenarios come from the validation seeds (20,000,000 on) by default. A diagnostic for docs/RESULTS.md
(eighteenth session).
"""

import torch
from diag_args import checkpoint_parser

from dmps_verify.policies import load_policy
from dmps_verify.simulate import scenarios_for
from dmps_verify.train import team_credit
from sim.env import IntersectionEnv

opt = checkpoint_parser(__doc__).parse_args()
pol = load_policy(opt.folder)
scen = scenarios_for(opt.density, opt.episodes, opt.seed0)
env = IntersectionEnv(pol.cfg, max(len(s.vehicles) for s in scen), max(len(s.robots) for s in scen))
obs = env.reset(scen)
credit, steps = 0.0, 0
with torch.no_grad():
    while not bool(env.done().all()):
        res = env.step(pol(env.batch, env.state, obs))
        obs = res.obs
        progress = res.terms["progress"]
        credit += float(team_credit(torch.zeros_like(progress), progress, res.acted, 1.0).sum())
        steps += int(res.acted.sum())
print(
    f"{opt.folder} {opt.density} ({opt.episodes} episodes from seed {opt.seed0}): team credit at coefficient 1 "
    f"{credit / max(steps, 1):.4f} per acting agent-step; time penalty {pol.cfg.reward.time_per_step} "
    f"({steps} agent-steps)"
)
