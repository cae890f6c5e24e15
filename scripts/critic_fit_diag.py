"""Can the DMPS critic fit its held-action targets at all? A fit on a fixed set, with a held-out part.

    .venv/bin/python scripts/critic_fit_diag.py CHECKPOINT_DIR [--rollouts R] [--steps N] [--widths 64,256]

Collects the held-action targets of training (``Trainer.held_targets``: states of the checkpoint's own
stochastic policy in dense traffic, the executed action and random ones held over H steps, the simulator's
cost with the others on their recorded paths) from R rollouts of 16 scenes, splits them 80 / 20, and fits
``controllers.dmps.held_action_loss`` alone with Adam for N steps (minibatch 512):

- the checkpoint's own model, from its weights;
- fresh models of each width in ``--widths`` (latent and hidden), from scratch.

It prints the fit's loss on both parts at the start and the end, split into the plain regression and the
contrast between the held actions of one state, and the correlation between learned and true differences
between held actions on the held-out part. A loss that stays high on the fitted part says the model cannot
represent the targets; one that falls there but not on the held-out part says the targets are not
predictable from the observation. A diagnostic for docs/RESULTS.md.
"""

import argparse
import copy
import dataclasses

import torch
from held_fit import collect_held_set, fit_held, held_cost_correlations

from controllers.dmps import DMPSModel, held_action_loss
from dmps_verify.policies import load_policy

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("folder")
parser.add_argument("--rollouts", type=int, default=16)
parser.add_argument("--steps", type=int, default=1500)
parser.add_argument("--widths", default="64,256")
opt = parser.parse_args()

pol = load_policy(opt.folder)
_, data, fit_idx, val_idx = collect_held_set(pol, opt.rollouts, num_envs=16)
obs, held, target, valid = data
n = len(obs)
print(
    f"{opt.folder}: {n} held-action states x {held.shape[1]} actions x H {target.shape[-1]}, target mean "
    f"{float(target[valid].mean()):.3f}, share > 0 {100 * float((target[valid] > 0).float().mean()):.0f}%"
)


def losses(model: DMPSModel, idx: torch.Tensor) -> tuple[float, float, float]:
    """(plain, contrast, correlation of the learned and true differences between held actions)."""
    part = tuple(x[idx] for x in data)
    with torch.no_grad():
        plain = float(held_action_loss(model, *part, contrast_weight=0.0))
        both = float(held_action_loss(model, *part, contrast_weight=1.0))
    return plain, both - plain, held_cost_correlations(model, data, idx)[0]


def fit(name: str, model: DMPSModel) -> None:
    before = losses(model, fit_idx), losses(model, val_idx)
    fit_held(model, data, fit_idx, opt.steps)
    after = losses(model, fit_idx), losses(model, val_idx)
    for label, (f, v) in (("start", before), (f"after {opt.steps} steps", after)):
        print(
            f"  {name}, {label}: fitted part plain {f[0]:.4f} contrast {f[1]:.4f} corr {f[2]:+.2f}; "
            f"held-out plain {v[0]:.4f} contrast {v[1]:.4f} corr {v[2]:+.2f}"
        )


fit("checkpoint's model", copy.deepcopy(pol.agents.dmps))
for width in (int(w) for w in opt.widths.split(",") if w):
    torch.manual_seed(0)
    cfg = dataclasses.replace(pol.agents.dmps.cfg, latent_dim=width, hidden_dim=width)
    fit(f"fresh model, width {width}", DMPSModel(cfg))
