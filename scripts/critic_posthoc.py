"""Does a better-fitted critic make the shipped DMPS correction safer? A post-hoc fit, then a checkpoint.

    .venv/bin/python scripts/critic_posthoc.py CHECKPOINT_DIR OUT_DIR [--rollouts R] [--samples S] [--steps N]

The actor is left as trained. Only the DMPS model (encoder, latent dynamics, critic) is fitted again, with
``controllers.dmps.held_action_loss`` alone, on the held-action targets of training (``Trainer.held_targets``)
collected from R rollouts of the checkpoint's own stochastic policy in dense traffic (S states per rollout).
The twelfth session's ``critic_fit_diag.py`` found the critic short of data: four times its states lifted the
held-out correlation of learned and true action differences from 0.29 to 0.59. This script asks whether that
carries over to closed-loop safety: it writes ``OUT_DIR/final.{safetensors,json}`` (the checkpoint with the
refitted model, its config unchanged), to be read with ``eval_by_class.py`` like any checkpoint. It prints the
held-out loss and correlation before and after, on a 20% part of the states kept out of the fit.
A diagnostic for docs/RESULTS.md; nothing here is shipped.
"""

import argparse
import json
import time
from pathlib import Path

import torch
from held_fit import collect_held_set, fit_held, held_cost_correlations

from controllers.dmps import held_action_loss
from dmps_verify import checkpoint
from dmps_verify.policies import load_policy

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("folder")
parser.add_argument("out")
parser.add_argument("--rollouts", type=int, default=40)
parser.add_argument("--samples", type=int, default=2048, help="held-action states per rollout")
parser.add_argument("--steps", type=int, default=4000, help="Adam steps of the fit (minibatch 512)")
parser.add_argument("--lr", type=float, default=1e-3)
opt = parser.parse_args()

t0 = time.time()
pol = load_policy(opt.folder)
trainer, data, fit_idx, val_idx = collect_held_set(pol, opt.rollouts + 2, num_envs=32, held_samples=opt.samples)
obs, held, target, valid = data
n = len(obs)
print(
    f"{opt.folder}: {n} held-action states x {held.shape[1]} actions x H {target.shape[-1]} in "
    f"{time.time() - t0:.0f} s; target mean {float(target[valid].mean()):.3f}"
)


def report(label: str) -> None:
    with torch.no_grad():
        loss = float(held_action_loss(model, *(x[val_idx] for x in data)))
    corr, level = held_cost_correlations(model, data, val_idx)
    print(f"  {label}: held-out loss {loss:.4f}, corr of action differences {corr:+.2f}, of C itself {level:+.2f}")


model = trainer.agents.dmps
report("as trained")


def every(step: int) -> None:
    if step % 1000 == 0:
        report(f"after {step} steps")


fit_held(model, data, fit_idx, opt.steps, opt.lr, every)
info = json.loads((Path(opt.folder) / "final.json").read_text())["info"]
info["posthoc_critic"] = {"source": opt.folder, **vars(opt), "states": n}
checkpoint.save(opt.out, "final", {"agents": trainer.agents.state_dict()}, info)
print(f"wrote {opt.out}/final in {time.time() - t0:.0f} s")
