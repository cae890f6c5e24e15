"""Per-vehicle reward terms of a checkpoint's deterministic policy; for AM-MAPPO also of a greedy
driver under the same mask (is waiting what the reward prefers?).

    .venv/bin/python scripts/reward_terms_diag.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S]

The greedy driver keeps the trained robots and drives every vehicle at the highest acceleration
the mask allows with zero steering (full braking when every action is forbidden). Each line gives
the vehicles' outcomes and their undiscounted reward terms summed per spawned vehicle. Scenarios
come from the validation seeds (20,000,000 on) by default. A diagnostic for docs/RESULTS.md.
"""

import torch
from diag_args import checkpoint_parser

from controllers.action_mask import VEHICLE_BRAKE_INDEX, action_mask, vehicle_actions
from dmps_verify.policies import load_policy
from dmps_verify.simulate import scenarios_for
from sim.env import IntersectionEnv
from sim.metrics import outcomes

parser = checkpoint_parser(__doc__)
opt = parser.parse_args()

pol = load_policy(opt.folder)
acts = vehicle_actions()
straight_speed = torch.where(acts[:, 1] == 0, acts[:, 0], torch.tensor(-100.0))


def greedy_under_mask(batch, state, obs):
    """The trained policy's robots; vehicles take the fastest allowed straight action."""
    action = pol(batch, state, obs).clone()
    nv = int(batch.is_vehicle.sum())
    mv, _ = action_mask(batch, state, pol.cfg)
    best = torch.where(mv, straight_speed, torch.tensor(-1e9)).argmax(-1)
    action[:, :nv] = acts[torch.where(mv.any(-1), best, VEHICLE_BRAKE_INDEX)].to(action.dtype)
    return action


scenarios = scenarios_for(opt.density, opt.episodes, opt.seed0)
controllers = [("policy", pol)]
if pol.variant == "am":
    controllers.append(("greedy under the mask", greedy_under_mask))
print(f"{opt.folder} ({pol.variant}) {opt.density}, {opt.episodes} episodes from seed {opt.seed0}")
for name, controller in controllers:
    env = IntersectionEnv(pol.cfg, max(len(s.vehicles) for s in scenarios), max(len(s.robots) for s in scenarios))
    obs = env.reset(scenarios)
    nv = int(env.batch.is_vehicle.sum())
    sums: dict[str, float] = {}
    with torch.no_grad():
        while not bool(env.done().all()):
            res = env.step(controller(env.batch, env.state, obs))
            obs = res.obs
            for term, value in res.terms.items():
                sums[term] = sums.get(term, 0.0) + float(value[:, :nv].sum())
    o = outcomes(env.batch, env.state, pol.cfg.dt_s)
    veh = o.is_vehicle & o.spawned
    n = max(int(veh.sum()), 1)
    share = {k: 100 * float((getattr(o, k) & veh).sum()) / n for k in ("finished", "collided", "offroad")}
    terms = ", ".join(f"{t} {v / n:+.2f}" for t, v in sums.items())
    print(
        f"  {name}: {n} vehicles, finish {share['finished']:.1f}%, collide {share['collided']:.1f}%, "
        f"off road {share['offroad']:.1f}%; reward per vehicle {sum(sums.values()) / n:+.2f} = {terms}"
    )
