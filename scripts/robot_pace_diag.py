"""How fast do a checkpoint's robots go, and why do they time out? (deterministic policy)

    .venv/bin/python scripts/robot_pace_diag.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S] [--alpha A]

A robot spawns by 10 s and needs 15.8 s (perpendicular corridor) or 22.4 s (diagonal) at its top speed,
1.39 m/s, so it has at least 12.6 s to spare before the 45 s limit. This prints, for the robots still on
the map at the limit (timed out): how many are moving, how many have another agent within 3 m, how long
they stood (speed under 0.05 m/s) over the episode and where along their corridor; and for every active
robot, its mean speed, and the speed quartiles of the robots with no other agent within 5 m (centre
distance). Scenarios come from the validation seeds (20,000,000 on) by default; ``--alpha`` overrides a
DMPS model's correction step size. A diagnostic for docs/RESULTS.md.
"""

import torch
from diag_args import checkpoint_parser, override_alpha, run_and_report

from dmps_verify.policies import load_policy
from sim.geometry import pairwise_signed_distance

STANDING_MPS = 0.05
FREE_M = 5.0

parser = checkpoint_parser(__doc__)
parser.add_argument("--alpha", type=float, default=None)
opt = parser.parse_args()
pol = load_policy(opt.folder)
override_alpha(pol, opt.alpha)

batches = []  # one list of per-step records per batch of episodes


class Probe:
    """Records, before each step, what this diagnostic reads of the state."""

    def __call__(self, batch, state, obs):
        if state.step.max() == 0 or not batches:
            batches.append({"batch": batch, "steps": []})
        rec = {k: getattr(state, k).clone() for k in ("active", "pos_m", "heading_rad", "speed_mps", "s_m")}
        batches[-1]["steps"].append(rec)
        return pol(batch, state, obs)


run_and_report(
    opt, Probe(), pol.cfg, detail=f"alpha {pol.agents.dmps.cfg.alpha if opt.alpha is not None else 'as trained'}: "
)
n_timed_out = n_moving = n_near = 0
stand_s, stand_where, free_v, all_v = [], [], [], []
for rec in batches:
    b, steps = rec["batch"], rec["steps"]
    robot = ~b.is_vehicle
    last = steps[-1]
    out = last["active"] & robot  # on the map at the last step: timed out (or finishing in that step)
    sd = pairwise_signed_distance(last["pos_m"], last["heading_rad"], b.half_extent_m)
    eye = torch.eye(sd.shape[-1], dtype=torch.bool)
    sd = torch.where(last["active"][:, :, None] & last["active"][:, None, :] & ~eye, sd, torch.inf)
    n_timed_out += int(out.sum())
    n_moving += int((out & (last["speed_mps"] >= STANDING_MPS)).sum())
    n_near += int((out & (sd.min(-1).values < 3.0)).sum())
    stood = torch.zeros_like(last["speed_mps"])
    for s in steps:
        standing = s["active"] & robot & (s["speed_mps"] < STANDING_MPS)
        stood += standing
        stand_where.append((s["s_m"] / b.route_length_m)[standing & out])
        centre = (s["pos_m"][:, :, None] - s["pos_m"][:, None, :]).norm(dim=-1)
        centre = torch.where(s["active"][:, None, :] & ~eye, centre, torch.inf)
        act = s["active"] & robot
        free_v.append(s["speed_mps"][act & (centre.min(-1).values > FREE_M)])
        all_v.append(s["speed_mps"][act])
    stand_s.append(stood[out] * pol.cfg.dt_s)
stand_s, where = torch.cat(stand_s), torch.cat(stand_where)
fv, av = torch.cat(free_v), torch.cat(all_v)
print(f"timed-out robots: {n_timed_out}; moving at the limit: {n_moving}; another agent within 3 m: {n_near}")
if n_timed_out:
    print(f"  standing time per timed-out robot: median {stand_s.median():.1f} s, mean {stand_s.mean():.1f} s")
    if len(where):
        q = where.quantile(torch.tensor([0.1, 0.5, 0.9]))
        print(f"  where they stood (fraction of the corridor): 10/50/90% {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f}")
q = fv.quantile(torch.tensor([0.25, 0.5, 0.75]))
print(
    f"robot speed: mean {av.mean():.2f} m/s over active robot-steps; with nothing within {FREE_M:.0f} m: "
    f"mean {fv.mean():.2f}, quartiles {q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f} m/s (top speed 1.39)"
)
