"""Why an AM-MAPPO checkpoint's vehicles wait or leave the road: the mask or the learned policy?

    .venv/bin/python scripts/am_wait_diag.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S]

Runs the deterministic policy and, on every active vehicle-step, recomputes the action mask to
count the steps where every candidate is forbidden (the mask forces full braking) against those
where the vehicle stands still (speed < 0.3 m/s) with an acceleration allowed and the policy picks
a non-positive one, and the steps where it steers (|steering| > 0) though a straight action is
allowed (the policy's choice) or because none is (the mask's). It also prints the policy's
marginal distribution over the acceleration levels and where along their route (arc length s) the
standing vehicles are. Scenarios come from the validation seeds (20,000,000 on) by default. A
diagnostic for docs/RESULTS.md.
"""

import torch
from diag_args import checkpoint_parser, run_and_report

from controllers.action_mask import VEHICLE_ACCELS, action_mask, vehicle_actions
from dmps_verify.policies import load_policy

STANDING_MPS = 0.3

parser = checkpoint_parser(__doc__)
opt = parser.parse_args()

pol = load_policy(opt.folder)
if pol.variant != "am":
    parser.error(f"{opt.folder} is a {pol.variant!r} checkpoint; this diagnostic reads AM-MAPPO's mask")
acts = vehicle_actions()
n_acc = len(VEHICLE_ACCELS)
straight = acts[:, 1] == 0
count = {
    "active": 0,
    "all forbidden": 0,
    "standing, accel allowed": 0,
    "standing, accel allowed, picks <= 0": 0,
    "steers, a straight action allowed": 0,
    "steers, no straight action allowed": 0,
}
marginal = torch.zeros(n_acc)
standing_s = []


class Probe:
    """Wraps the policy; counts on the state it is called with, before the step."""

    def __call__(self, batch, state, obs):
        nv = int(batch.is_vehicle.sum())
        mv, _ = action_mask(batch, state, pol.cfg)
        action = pol(batch, state, obs)
        active = state.active[:, :nv]
        probs = pol.agents.actor_v.dist(obs[:, :nv], mv | ~mv.any(-1, keepdim=True)).probs
        marginal.add_(probs.reshape(*probs.shape[:-1], n_acc, -1).sum(-1)[active].sum(0))
        accel_ok = (mv & (acts[:, 0] > 0)).any(-1)
        standing = active & (state.speed_mps[:, :nv] < STANDING_MPS) & accel_ok
        count["active"] += int(active.sum())
        count["all forbidden"] += int((active & ~mv.any(-1)).sum())
        count["standing, accel allowed"] += int(standing.sum())
        count["standing, accel allowed, picks <= 0"] += int((standing & (action[:, :nv, 0] <= 0)).sum())
        steers = active & (action[:, :nv, 1].abs() > 0)
        straight_ok = (mv & straight).any(-1)
        count["steers, a straight action allowed"] += int((steers & straight_ok).sum())
        count["steers, no straight action allowed"] += int((steers & ~straight_ok).sum())
        standing_s.append(state.s_m[:, :nv][standing])
        return action


run_and_report(opt, Probe(), pol.cfg)
total = max(count["active"], 1)
for key, value in count.items():
    print(f"  {key}: {value} vehicle-steps ({100 * value / total:.1f}%)")
mass = (marginal / total).tolist()
shares = ", ".join(f"{a:+.1f}: {100 * p:.1f}%" for a, p in zip(VEHICLE_ACCELS, mass, strict=True))
print(f"  policy's mass per acceleration level (m/s^2): {shares}")
s = torch.cat(standing_s)
if len(s):
    q = torch.quantile(s, torch.tensor([0.1, 0.5, 0.9])).tolist()
    print(f"  standing vehicles' arc length along the route, 10/50/90%: {q[0]:.1f} / {q[1]:.1f} / {q[2]:.1f} m")
