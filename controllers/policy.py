"""MAPPO networks (Yu et al., 2022): per-class actors with shared parameters, centralised critics.

- Vehicles: a 2D diagonal Gaussian over normalised (acceleration, steering); robots: 1D.
  Samples are executed after clipping to [-1, 1]; log-probabilities are of the unclipped sample.
- Discrete variant (AM-MAPPO): a categorical head over a per-class action set.
- Critics: one per class, on the agent's own observation concatenated with the global state (the
  proprioception of every slot), so a mixed team's critic sees both classes.
Inputs pass through LayerNorm first.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.distributions import Categorical, Normal


def mlp(inp: int, hidden: int, out: int, layers: int = 2) -> nn.Sequential:
    mods: list[nn.Module] = [nn.LayerNorm(inp)]
    d = inp
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.Tanh()]
        d = hidden
    mods.append(nn.Linear(d, out))
    return nn.Sequential(*mods)


class GaussianActor(nn.Module):
    """mu(o) and a state-independent log std, per class.

    Args:
        log_std_init: initial log std, one value for every component or one per component.
        mean_init: initial mean (the output bias; the last layer's weights start near zero), one
            per component; zeros by default.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        hidden: int = 128,
        log_std_init: float | Sequence[float] = -0.5,
        mean_init: Sequence[float] | None = None,
    ):
        super().__init__()
        self.net = mlp(obs_dim, hidden, act_dim)
        init = torch.as_tensor(log_std_init, dtype=torch.float32).expand(act_dim).clone()
        self.log_std = nn.Parameter(init)
        with torch.no_grad():
            self.net[-1].weight.mul_(0.01)
            self.net[-1].bias.zero_()
            if mean_init is not None:
                self.net[-1].bias.copy_(torch.as_tensor(mean_init, dtype=torch.float32))

    def dist(self, obs: torch.Tensor) -> Normal:
        return Normal(self.net(obs), self.log_std.clamp(-5.0, 1.0).exp())

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


class CategoricalActor(nn.Module):
    """Logits over a discrete action set; invalid actions are masked to -inf."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int = 128):
        super().__init__()
        self.net = mlp(obs_dim, hidden, n_actions)
        with torch.no_grad():
            self.net[-1].weight.mul_(0.01)
            self.net[-1].bias.zero_()

    def dist(self, obs: torch.Tensor, valid: torch.Tensor | None = None) -> Categorical:
        logits = self.net(obs)
        if valid is not None:
            logits = logits.masked_fill(~valid, -1e9)
        return Categorical(logits=logits)


class Critic(nn.Module):
    def __init__(self, obs_dim: int, global_dim: int, hidden: int = 128):
        super().__init__()
        self.net = mlp(obs_dim + global_dim, hidden, 1)

    def forward(self, obs: torch.Tensor, global_state: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat((obs, global_state), -1))[..., 0]


class ValueNorm(nn.Module):
    """Running mean and variance of the value targets (on by default in MAPPO)."""

    def __init__(self, beta: float = 0.999):
        super().__init__()
        self.beta = beta
        self.register_buffer("mean", torch.zeros(()))
        self.register_buffer("mean_sq", torch.zeros(()))
        self.register_buffer("debias", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        self.mean.mul_(self.beta).add_((1 - self.beta) * x.mean())
        self.mean_sq.mul_(self.beta).add_((1 - self.beta) * x.square().mean())
        self.debias.mul_(self.beta).add_(1 - self.beta)

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        d = self.debias.clamp_min(1e-5)
        mean = self.mean / d
        var = (self.mean_sq / d - mean.square()).clamp_min(1e-2)
        return mean, var.sqrt()

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self.stats()
        return (x - m) / s

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        m, s = self.stats()
        return x * s + m


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    return (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum()
