"""Where a DMPS checkpoint's learned cost sits: C at the policy's own action, per class, moving or standing.

    .venv/bin/python scripts/dmps_cost_diag.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S]

Runs the deterministic policy (with its correction, as evaluated) and, on every active agent-step,
evaluates the trajectory cost C(o, mu(o)) of the nominal action, split by class and by whether the
agent stands (speed < 0.3 m/s). It prints the count, mean and quantiles of each group, and the
robots' nominal acceleration command (its mean and the share above 0): a policy that has learnt to
freeze shows a near-zero C and a brake. Scenarios come from the validation seeds (20,000,000 on) by
default. A diagnostic for docs/RESULTS.md.
"""

import torch
from diag_args import checkpoint_parser, run_and_report

from controllers.variants import variant_spec
from dmps_verify.policies import load_policy

STANDING_MPS = 0.3
QUANTILES = (0.25, 0.5, 0.75, 0.9, 0.99)

parser = checkpoint_parser(__doc__)
opt = parser.parse_args()

pol = load_policy(opt.folder)
if not variant_spec(pol.variant).uses_dmps_model:
    parser.error(f"{opt.folder} is a {pol.variant!r} checkpoint; this diagnostic reads a DMPS model")
groups: dict[str, list[torch.Tensor]] = {"vehicles moving": [], "vehicles standing": []}
groups |= {"robots moving": [], "robots standing": []}
robot_command: list[torch.Tensor] = []


class Probe:
    """Wraps the policy; records on the state it is called with, before the step."""

    def __call__(self, batch, state, obs):
        nv = int(batch.is_vehicle.sum())
        nominal = pol.nominal(obs, nv)
        cost = pol.agents.dmps.trajectory_cost(obs, nominal)
        standing = state.speed_mps < STANDING_MPS
        for name, cols in (("vehicles", slice(0, nv)), ("robots", slice(nv, None))):
            active = state.active[:, cols]
            groups[f"{name} moving"].append(cost[:, cols][active & ~standing[:, cols]])
            groups[f"{name} standing"].append(cost[:, cols][active & standing[:, cols]])
        robot_command.append(nominal[:, nv:, 0][state.active[:, nv:]])
        return pol(batch, state, obs)


run_and_report(opt, Probe(), pol.cfg, f"H {pol.agents.dmps.cfg.horizon}, ")
for name, parts in groups.items():
    values = torch.cat(parts)
    if not len(values):
        print(f"  {name}: no agent-steps")
        continue
    q = torch.quantile(values, torch.tensor(QUANTILES, dtype=values.dtype)).tolist()
    qs = " / ".join(f"{x:.3f}" for x in q)
    print(f"  {name}: {len(values)} agent-steps, C mean {values.mean():.3f}, quantiles {QUANTILES}: {qs}")
cmd = torch.cat(robot_command)
if len(cmd):
    share = 100 * (cmd > 0).float().mean()
    print(f"  robots' nominal command (normalised): mean {cmd.mean():+.3f}, share > 0 {share:.0f}%")
