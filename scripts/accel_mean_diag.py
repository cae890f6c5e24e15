"""Where does a checkpoint put its acceleration mean, against what the dynamics can do at each speed?

    .venv/bin/python scripts/accel_mean_diag.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S] [--name final]

Runs the deterministic policy (DMPS variants with their correction) and reads, on every active agent-step,
the actor's raw Gaussian mean of the acceleration in normalised units, before any clip. At standstill every
command below 0 m/s^2 moves the agent as 0 m/s^2 does, and at top speed every command above it, so a mean
far beyond that edge explores only one side of it in training (``TrainArgs.effective_bound_coef``). Per class
and speed band it prints the 10/50/90% quantiles of the mean, where 0 m/s^2 lies, and the chance that the
class's Gaussian (its learnt std) samples a command above 0 m/s^2 at the median mean. Scenarios come from
the validation seeds (20,000,000 on) by default. A diagnostic for docs/RESULTS.md.
"""

import math

import torch
from diag_args import checkpoint_parser, run_and_report

from dmps_verify.policies import load_policy
from sim.spaces import PROPRIO_FEATURES, normalize_action, slot_action_bounds

BANDS = ((0.0, 0.02), (0.02, 0.3), (0.3, 0.7), (0.7, 0.98), (0.98, 1.01))
"""Speed bands, as fractions of the class's top speed."""

parser = checkpoint_parser(__doc__)
parser.add_argument("--name", default="final")
opt = parser.parse_args()
pol = load_policy(opt.folder, opt.name)
if pol.variant == "am":
    parser.error("AM-MAPPO acts from a discrete set; this diagnostic reads a Gaussian mean")
speed_i = PROPRIO_FEATURES.index("speed_frac")
seen = {"vehicles": [], "robots": []}
zero = {}


class Probe:
    """Records the raw means and speeds of the active agents before each step."""

    def __call__(self, batch, state, obs):
        nv = int(batch.is_vehicle.sum())
        with torch.no_grad():
            mv = pol.agents.actor_v.mean(obs[:, :nv])[..., 0]
            mr = pol.agents.actor_r.mean(obs[:, nv:])[..., 0]
        for name, sl, mean in (("vehicles", slice(0, nv), mv), ("robots", slice(nv, None), mr)):
            act = state.active[:, sl]
            seen[name].append((obs[:, sl, speed_i][act], mean[act]))
            if name not in zero:
                low, high = slot_action_bounds(pol.cfg, batch.is_vehicle, torch.float32)
                k = 0 if name == "vehicles" else nv
                zero[name] = float(normalize_action(torch.zeros(2, dtype=low.dtype), low[k], high[k])[0])
        return pol(batch, state, obs)


run_and_report(opt, Probe(), pol.cfg)
log_std = {"vehicles": pol.agents.actor_v.log_std, "robots": pol.agents.actor_r.log_std}
for name, recs in seen.items():
    speed = torch.cat([r[0] for r in recs])
    mean = torch.cat([r[1] for r in recs])
    std = float(log_std[name].detach().clamp(-5.0, 1.0).exp()[0])
    print(f"{name}: 0 m/s^2 at {zero[name]:+.3f} (normalised), acceleration std {std:.3f}")
    for lo, hi in BANDS:
        sel = (speed >= lo) & (speed < hi)
        if not sel.any():
            continue
        q = mean[sel].quantile(torch.tensor([0.1, 0.5, 0.9]))
        above = 0.5 * math.erfc((zero[name] - float(q[1])) / (std * math.sqrt(2)))
        print(
            f"  speed {lo:.2f}-{hi:.2f} of top: {int(sel.sum())} steps, mean 10/50/90% "
            f"{q[0]:+.2f} / {q[1]:+.2f} / {q[2]:+.2f}; P(sample > 0 m/s^2 | median mean) {above:.3f}"
        )
