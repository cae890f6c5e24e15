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
import dataclasses
import json
import time
from pathlib import Path

import torch

from controllers.dmps import held_action_loss
from dmps_verify import checkpoint
from dmps_verify.policies import load_policy
from dmps_verify.train import Trainer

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
args = dataclasses.replace(
    pol.args, curriculum="", num_envs=32, seed=pol.args.seed + 7919, compile=False, held_samples=opt.samples
)
trainer = Trainer(args)
trainer.agents.load_state_dict(pol.agents.state_dict())
trainer.reset_all()
parts = []
with torch.no_grad():
    for r in range(opt.rollouts + 2):
        roll = trainer.rollout()
        if r >= 2:  # the first rollouts start every scene empty
            held = trainer.held_targets(roll)
            if held is not None:
                parts.append(held)
obs, held, target, valid = (torch.cat([p[j] for p in parts]) for j in range(4))
n = len(obs)
perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
fit_idx, val_idx = perm[: int(0.8 * n)], perm[int(0.8 * n) :]
print(
    f"{opt.folder}: {n} held-action states x {held.shape[1]} actions x H {target.shape[-1]} in "
    f"{time.time() - t0:.0f} s; target mean {float(target[valid].mean()):.3f}"
)


def report(model, label: str) -> None:
    with torch.no_grad():
        loss = float(held_action_loss(model, obs[val_idx], held[val_idx], target[val_idx], valid[val_idx]))
        pred_c = model.trajectory_cost(obs[val_idx][:, None].expand(-1, held.shape[1], -1), held[val_idx])
        true_c = torch.where(valid[val_idx], target[val_idx], 0.0).amax(-1)
        d_pred = (pred_c - pred_c.mean(1, keepdim=True)).flatten()
        d_true = (true_c - true_c.mean(1, keepdim=True)).flatten()
        corr = float(torch.corrcoef(torch.stack((d_pred, d_true)))[0, 1])
        level = float(torch.corrcoef(torch.stack((pred_c.flatten(), true_c.flatten())))[0, 1])
    print(f"  {label}: held-out loss {loss:.4f}, corr of action differences {corr:+.2f}, of C itself {level:+.2f}")


model = trainer.agents.dmps
report(model, "as trained")
optim = torch.optim.Adam(model.parameters(), lr=opt.lr)
gen = torch.Generator().manual_seed(1)
for step in range(opt.steps):
    mb = fit_idx[torch.randint(len(fit_idx), (512,), generator=gen)]
    loss = held_action_loss(model, obs[mb], held[mb], target[mb], valid[mb])
    optim.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optim.step()
    if (step + 1) % 1000 == 0:
        report(model, f"after {step + 1} steps")
info = json.loads((Path(opt.folder) / "final.json").read_text())["info"]
info["posthoc_critic"] = {"source": opt.folder, **vars(opt), "states": n}
checkpoint.save(opt.out, "final", {"agents": trainer.agents.state_dict()}, info)
print(f"wrote {opt.out}/final in {time.time() - t0:.0f} s")
