"""What ``critic_fit_diag.py`` and ``critic_posthoc.py`` share: a fixed set of held-action targets collected under a
checkpoint's own policy, a fit of a DMPS model to it, and how well the fit ranks the held actions."""

import dataclasses
from collections.abc import Callable

import torch

from controllers.dmps import DMPSModel, held_action_loss
from dmps_verify.train import Trainer

HeldSet = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""obs (S, O), held (S, K, A), target (S, K, H), valid (S, K, H): ``held_action_loss``'s arguments."""


def collect_held_set(pol, rollouts: int, **overrides) -> tuple[Trainer, HeldSet, torch.Tensor, torch.Tensor]:
    """The held-action targets of training (``Trainer.held_targets``) from ``rollouts`` rollouts of ``pol``'s own
    stochastic policy in its training density, less the first two (they start every scene empty); ``overrides``
    change the checkpoint's ``TrainArgs`` (``num_envs``, ``held_samples``). Returns the trainer (its agents are
    ``pol``'s weights), the set, and an 80 / 20 split of its states (fitted part, held-out part)."""
    args = dataclasses.replace(pol.args, curriculum="", seed=pol.args.seed + 7919, compile=False, **overrides)
    trainer = Trainer(args)
    trainer.agents.load_state_dict(pol.agents.state_dict())
    trainer.reset_all()
    parts = []
    with torch.no_grad():
        for r in range(rollouts):
            roll = trainer.rollout()
            if r >= 2:
                held = trainer.held_targets(roll)
                if held is not None:
                    parts.append(held)
    data = tuple(torch.cat([p[j] for p in parts]) for j in range(4))
    n = len(data[0])
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    return trainer, data, perm[: int(0.8 * n)], perm[int(0.8 * n) :]


def fit_held(
    model: DMPSModel,
    data: HeldSet,
    idx: torch.Tensor,
    steps: int,
    lr: float = 1e-3,
    every: Callable[[int], None] | None = None,
) -> None:
    """Fits ``model`` to the states ``idx`` of ``data`` with ``held_action_loss`` alone: Adam, minibatches of 512,
    gradients clipped at norm 1. ``every(step)`` is called after each step (1-based)."""
    obs, held, target, valid = data
    optim = torch.optim.Adam(model.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(1)
    for step in range(steps):
        mb = idx[torch.randint(len(idx), (512,), generator=gen)]
        loss = held_action_loss(model, obs[mb], held[mb], target[mb], valid[mb])
        optim.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()
        if every is not None:
            every(step + 1)


@torch.no_grad()
def held_cost_correlations(model: DMPSModel, data: HeldSet, idx: torch.Tensor) -> tuple[float, float]:
    """On the states ``idx``: the correlation of the learned and true differences of the trajectory cost C between
    the held actions of one state (what the correction follows), and that of C itself."""
    obs, held, target, valid = (x[idx] for x in data)
    pred_c = model.trajectory_cost(obs[:, None].expand(-1, held.shape[1], -1), held)  # (S, K)
    true_c = torch.where(valid, target, 0.0).amax(-1)
    d_pred = (pred_c - pred_c.mean(1, keepdim=True)).flatten()
    d_true = (true_c - true_c.mean(1, keepdim=True)).flatten()
    diff = float(torch.corrcoef(torch.stack((d_pred, d_true)))[0, 1])
    level = float(torch.corrcoef(torch.stack((pred_c.flatten(), true_c.flatten())))[0, 1])
    return diff, level
