"""DMPS: differentiable model predictive safety (paper Sec. III-B/C, DESIGN.md section 6).

Encoder, latent dynamics and a non-negative safety critic:

    z_0 = phi(o),    z_{k+1} = f(z_k, a),    c(z) >= 0,    C(o, a) = max_{k=1..H} c(z_k)

The future action is held at ``a`` over the horizon (our choice; the paper is silent). The
correction is one projected gradient step in normalised action units (paper Eq. 11):

    a' = clip(a - alpha * m * dC/da, -1, 1)

with ``m`` the mask of the action components the agent uses (a robot's second component is
unused). ``dC/da`` is the backpropagation through the unrolled model (paper Eq. 10).

Training (``dmps_losses``): a self-supervised latent consistency loss,
``|| f(z_t, a_t) - sg(phi(o_{t+1})) ||^2`` unrolled over the executed actions, plus regression of
``c`` at every predicted latent state onto the simulator's ground-truth cost
(``sim.safety.safety_cost``) at the matching future step.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class DMPSConfig:
    """Sizes and step of the DMPS safety layer."""

    obs_dim: int
    """Observation size (``sim.spaces.obs_dim``)."""
    act_dim: int = 2
    """Action size in normalised units (vehicles use 2, robots 1 of them)."""
    latent_dim: int = 64
    """Size of z. The paper uses 256 (``PAPER_PRESET``)."""
    hidden_dim: int = 64
    """Width of the hidden layer of each MLP."""
    horizon: int = 10
    """H, the number of predicted steps the cost is max-pooled over."""
    alpha: float = 0.3
    """Step size of the correction, in normalised action units per unit of dC/da."""

    def __post_init__(self) -> None:
        for name in ("obs_dim", "act_dim", "latent_dim", "hidden_dim", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"DMPSConfig.{name} must be >= 1")
        if self.alpha < 0:
            raise ValueError("DMPSConfig.alpha must be >= 0")

    def to_json(self) -> dict:
        return asdict(self)


PAPER_PRESET = {"latent_dim": 256, "hidden_dim": 256, "horizon": 10}
"""The paper's sizes (latent 256, H = 10)."""


@dataclass(frozen=True)
class CorrectionResult:
    """One DMPS correction, batched over leading dimensions (...)."""

    nominal: torch.Tensor
    """(..., A) the policy's action, normalised units."""
    corrected: torch.Tensor
    """(..., A) the corrected action, normalised units, within [-1, 1]."""
    cost: torch.Tensor
    """(...) C at the nominal action."""
    grad: torch.Tensor
    """(..., A) dC/da at the nominal action (masked components are zero)."""
    step_costs: torch.Tensor
    """(..., H) c(z_k) for k = 1..H at the nominal action."""
    alpha: float


class DMPSModel(nn.Module):
    """phi, f and c as small MLPs (tanh, so the cost is smooth in the action)."""

    def __init__(self, cfg: DMPSConfig):
        super().__init__()
        self.cfg = cfg
        h, z = cfg.hidden_dim, cfg.latent_dim
        self.encoder = nn.Sequential(nn.LayerNorm(cfg.obs_dim), nn.Linear(cfg.obs_dim, h), nn.Tanh(), nn.Linear(h, z))
        self.dyn_in = nn.Linear(z + cfg.act_dim, h)
        self.dyn_out = nn.Linear(h, z)
        self.critic = nn.Sequential(nn.Linear(z, h), nn.Tanh(), nn.Linear(h, 1), nn.Softplus())

    def step(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """z' = z + W_o tanh(W_i [z, a] + b_i) + b_o (a residual latent step)."""
        return z + self.dyn_out(torch.tanh(self.dyn_in(torch.cat((z, a), -1))))

    def step_costs(self, obs: torch.Tensor, action: torch.Tensor, horizon: int | None = None) -> torch.Tensor:
        """(..., H) c(z_k), k = 1..H, with the action held."""
        z = self.encoder(obs)
        costs = []
        for _ in range(horizon or self.cfg.horizon):
            z = self.step(z, action)
            costs.append(self.critic(z)[..., 0])
        return torch.stack(costs, -1)

    def trajectory_cost(self, obs: torch.Tensor, action: torch.Tensor, horizon: int | None = None) -> torch.Tensor:
        """(...) C = max_k c(z_k)."""
        return self.step_costs(obs, action, horizon).amax(-1)


def cost_and_grad(
    model: DMPSModel,
    obs: torch.Tensor,
    action: torch.Tensor,
    mask: torch.Tensor | None = None,
    method: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """C, dC/da (masked) and the per-step costs at ``action`` (normalised units).

    ``method="autograd"`` backpropagates through the unroll (the reference); ``"forward"``
    carries the tangents dz_k/da alongside z_k (forward-mode, A = 2 columns); ``"adjoint"``
    (what ``"auto"`` takes) runs the unroll on the hidden pre-activations with the layers folded
    together and backpropagates by hand from the maximising step only (``_cost_and_grad_adjoint``):
    about half the multiply-adds of either and a few small ops per step. All three give the same
    gradient (tests/test_dmps.py); docs/BENCHMARKS.md has their timings.
    """
    if method in ("auto", "adjoint"):
        return _cost_and_grad_adjoint(model, obs, action, mask)
    if method == "forward":
        return _cost_and_grad_forward(model, obs, action, mask)
    if method != "autograd":
        raise ValueError(f"unknown method {method!r}")
    with torch.enable_grad():
        a = action.detach().requires_grad_(True)
        steps = model.step_costs(obs.detach(), a)
        cost = steps.amax(-1)
        (grad,) = torch.autograd.grad(cost.sum(), a)
    if mask is not None:
        grad = grad * mask
    return cost.detach(), grad, steps.detach()


@torch.no_grad()
def _cost_and_grad_forward(model, obs, action, mask):
    """Forward-mode dC/da. With u = W_i [z, a] + b_i and h = tanh(u):

        z_{k+1} = z_k + W_o h + b_o
        J_{k+1} = J_k + W_o diag(1 - h^2) (W_iz J_k + W_ia),   J_0 = 0      (J = dz/da, Z x A)
        dc/da(z) = g(z)^T J with g the critic's input gradient,
          c(z) = softplus(w_2^T tanh(W_1 z + b_1) + b_2),  g = sigmoid(.) W_1^T (w_2 * (1 - t^2))

    and dC/da = dc/da at the maximising step (the max's subgradient used by autograd too).
    """
    z = model.encoder(obs)
    w_in, b_in = model.dyn_in.weight, model.dyn_in.bias
    zdim = z.shape[-1]
    w_iz, w_ia = w_in[:, :zdim], w_in[:, zdim:]  # (Hd, Z), (Hd, A)
    w_o, b_o = model.dyn_out.weight, model.dyn_out.bias  # (Z, Hd)
    lin1, lin2 = model.critic[0], model.critic[2]
    a_part = action @ w_ia.T + b_in  # (..., Hd) constant over the horizon
    n_act = action.shape[-1]
    # J is kept transposed, (..., A, Z), so every product below is one plain matrix multiply.
    jac_t = torch.zeros(*z.shape[:-1], n_act, zdim, dtype=z.dtype, device=z.device)
    w_ia_t = w_ia.T  # (A, Hd)
    best_cost = torch.full(z.shape[:-1], -torch.inf, dtype=z.dtype, device=z.device)
    best_grad = torch.zeros_like(action)
    costs = []
    for _ in range(model.cfg.horizon):
        h = torch.tanh(z @ w_iz.T + a_part)  # (..., Hd)
        z = z + h @ w_o.T + b_o
        # (dh/da)^T = (J^T W_iz^T + W_ia^T) diag(1 - h^2)
        dh_t = (jac_t @ w_iz.T + w_ia_t) * (1.0 - h * h)[..., None, :]  # (..., A, Hd)
        jac_t = jac_t + dh_t @ w_o.T  # (..., A, Z)
        t = torch.tanh(lin1(z))
        pre = lin2(t)[..., 0]
        c = torch.nn.functional.softplus(pre)
        g = torch.sigmoid(pre)[..., None] * ((lin2.weight[0] * (1.0 - t * t)) @ lin1.weight)  # (..., Z)
        grad = (jac_t @ g[..., :, None])[..., 0]  # (..., A)
        better = c > best_cost
        best_cost = torch.where(better, c, best_cost)
        best_grad = torch.where(better[..., None], grad, best_grad)
        costs.append(c)
    if mask is not None:
        best_grad = best_grad * mask
    return best_cost, best_grad, torch.stack(costs, -1)


@torch.no_grad()
def _cost_and_grad_adjoint(model, obs, action, mask):
    """dC/da by a hand-written backward pass over the folded unroll.

    With u_k = W_iz z_k + W_ia a + b_i (the dynamics' hidden pre-activation), v_k = W_1 z_k + b_1
    (the critic's) and h_k = tanh(u_k), the residual step z_{k+1} = z_k + W_o h_k + b_o gives

        u_{k+1} = u_k + (W_iz W_o) h_k + W_iz b_o,      v_{k+1} = v_k + (W_1 W_o) h_k + W_1 b_o,

    so z is never needed past z_0: one Hd x (Hd + Hc) product per step for [u, v] instead of three
    products through z. c_k = softplus(w_2^T tanh(v_k) + b_2) is read at every step, C = c_{k*} at the
    maximising step k*, and the backward pass carries mu_k = dC/du_k from k* down to 0 (mu_k = 0 for
    k >= k*), one Hd x Hd product per step:

        mu_j = mu_{j+1} + (1 - h_j^2) * ((W_iz W_o)^T mu_{j+1} + [j < k*] (W_1 W_o)^T nu),
        nu = dC/dv_{k*} = sigmoid(pre_{k*}) w_2 * (1 - tanh(v_{k*})^2),      dC/da = W_ia^T mu_0,

    the subgradient of the max that forward-mode takes (the first maximum).

    tanh is taken through the logistic function, tanh(u) = 2 sigmoid(2u) - 1, because ``torch.sigmoid`` runs
    about three times as fast as ``torch.tanh`` here and tanh was half the batched correction's time
    (docs/BENCHMARKS.md). The unroll carries x = 2u and y = 2v, and s = sigmoid(x) stands for h = 2s - 1
    with every affine map folded into the weights:

        x_{k+1} = x_k + s_k (4 M_u) + 2 (W_iz b_o - 1^T M_u),      1 - h^2 = 4 s (1 - s),

    with M_u = (W_iz W_o)^T the step as applied to a row of h (and alike for y). The same function as
    the tanh unroll of ``model.step_costs`` (``"autograd"``); the float32 results differ from it in the
    last bits only.
    """
    z0 = model.encoder(obs)
    lead, zdim, n_steps = z0.shape[:-1], z0.shape[-1], model.cfg.horizon
    z0 = z0.reshape(-1, zdim)  # (N, Z): every agent one row
    w_in, b_in = model.dyn_in.weight, model.dyn_in.bias
    w_iz, w_ia = w_in[:, :zdim], w_in[:, zdim:]  # (Hd, Z), (Hd, A)
    w_o, b_o = model.dyn_out.weight, model.dyn_out.bias  # (Z, Hd)
    lin1, lin2 = model.critic[0], model.critic[2]
    w_2 = lin2.weight[0]
    hd = w_iz.shape[0]
    w_uv = torch.cat((w_iz, lin1.weight))  # (Hd + Hc, Z): z to [u, v]
    step_t = (w_uv @ w_o).T  # (Hd, Hd + Hc): a row of h to the step of [u, v]
    shift = 2.0 * (w_uv @ b_o - step_t.sum(0))  # the step's constant part, for [x, y]
    step4 = 4.0 * step_t  # a row of s to the step of [x, y]
    step_x, step_y = step4[:, :hd].contiguous(), step4[:, hd:].contiguous()
    shift_x, shift_y = shift[:hd], shift[hd:]
    # x_k and y_k, one row per agent, each its own contiguous buffer stepped in place (an element-wise op runs
    # slower on a column slice of a joint buffer). The backward pass reads only the slopes and the critic's
    # sigmoids, which are kept per step; a buffer per step of [x, y] would cost a copy of it a step.
    s0 = torch.addmm(torch.cat((b_in, lin1.bias)), z0, w_uv.T).mul_(2.0)
    x, y = s0[:, :hd].contiguous(), s0[:, hd:].contiguous()
    x.addmm_(action.reshape(-1, action.shape[-1]), w_ia.T, alpha=2.0)
    slope = z0.new_empty(n_steps, z0.shape[0], hd)  # s_k (1 - s_k) = (1 - h_k^2) / 4, k = 0..H-1
    s_v = z0.new_empty(n_steps, z0.shape[0], y.shape[1])  # sigmoid(y_k), k = 1..H
    pre = z0.new_empty(n_steps, z0.shape[0])  # the critic's pre-activation at k = 1..H, less its constant
    s = z0.new_empty(z0.shape[0], hd)
    w_2x2 = 2.0 * w_2
    for k in range(n_steps):
        torch.sigmoid(x, out=s)
        torch.addcmul(s, s, s, value=-1.0, out=slope[k])
        x.addmm_(s, step_x).add_(shift_x)
        y.addmm_(s, step_y).add_(shift_y)
        torch.sigmoid(y, out=s_v[k])
        torch.mv(s_v[k], w_2x2, out=pre[k])
    pre = pre.T + (lin2.bias[0] - w_2.sum())  # (N, H): w_2^T (2 s_v - 1) + b_2
    costs = torch.nn.functional.softplus(pre)
    cost, k_star = costs.max(-1)  # k_star: index of c_{k*} among k = 1..H (first maximum)
    rows = torch.arange(z0.shape[0], device=z0.device)
    s_star = s_v[k_star, rows]  # (N, Hc)
    nu = torch.sigmoid(pre[rows, k_star])[:, None] * (4.0 * w_2) * (s_star - s_star * s_star)
    # The slopes are kept divided by 4, so both terms of the recursion carry the 4: q = 4 (W_1 W_o)^T nu, and
    # step_x^T = 4 (W_iz W_o) is M_u^T scaled alike.
    q = nu @ step_y.T  # (N, Hd)
    m_u4 = step_x.T
    reach = (torch.arange(n_steps, device=z0.device)[:, None] <= k_star).to(q.dtype)[..., None]  # [j < k*]
    mu = torch.zeros_like(q)
    g = torch.empty_like(q)
    for j in range(n_steps - 1, -1, -1):
        torch.mm(mu, m_u4, out=g)
        g.addcmul_(q, reach[j])
        mu.addcmul_(g, slope[j])
    cost, costs = cost.view(lead), costs.view(*lead, n_steps)
    grad = (mu @ w_ia).view(*lead, -1)  # (..., A)
    if mask is not None:
        grad = grad * mask
    return cost, grad, costs


def correct(
    model: DMPSModel,
    obs: torch.Tensor,
    action: torch.Tensor,
    mask: torch.Tensor | None = None,
    alpha: float | None = None,
    method: str = "auto",
) -> CorrectionResult:
    """The one-step projected gradient correction a' = clip(a - alpha * dC/da, -1, 1).

    Args:
        obs: (..., O) observations; action: (..., A) nominal actions in normalised units.
        mask: (..., A) or (A,) 1 for the components the agent uses.
        alpha: step size; default the model's.
    """
    alpha = model.cfg.alpha if alpha is None else alpha
    cost, grad, steps = cost_and_grad(model, obs, action, mask, method)
    corrected = (action - alpha * grad).clamp(-1.0, 1.0)
    if mask is not None:
        corrected = torch.where(mask > 0, corrected, action)
    return CorrectionResult(action.detach(), corrected.detach(), cost, grad, steps, alpha)


def dmps_losses(
    model: DMPSModel, obs: torch.Tensor, actions: torch.Tensor, target_cost: torch.Tensor, valid: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Training losses on sequences.

    Args:
        obs: (T + H + 1, M, O) observations of M agents along consecutive steps.
        actions: (T + H, M, A) executed actions, normalised units.
        target_cost: (T + H + 1, M) ground-truth cost at each step.
        valid: (T + H + 1, M) the agent is active at that step (an agent's later steps are
            invalid once it has ended).

    Returns:
        ``consistency`` and ``critic`` losses (means over valid entries) and their sum ``total``.
    """
    h = model.cfg.horizon
    t_len = obs.shape[0] - h - 1
    if t_len < 1:
        raise ValueError("need at least horizon + 2 steps")
    z_all = model.encoder(obs)  # (T+H+1, M, Z)
    target_z = z_all.detach()
    z = z_all[:t_len]
    cons, crit, n_c, n_k = 0.0, 0.0, 0.0, 0.0
    c0 = model.critic(z)[..., 0]
    v0 = valid[:t_len].float()
    crit = crit + ((c0 - target_cost[:t_len]).square() * v0).sum()
    n_k = n_k + v0.sum()
    alive = valid[:t_len].clone()
    for k in range(1, h + 1):
        z = model.step(z, actions[k - 1 : k - 1 + t_len])
        alive = alive & valid[k : k + t_len]
        w = alive.float()
        cons = cons + ((z - target_z[k : k + t_len]).square().mean(-1) * w).sum()
        crit = crit + ((model.critic(z)[..., 0] - target_cost[k : k + t_len]).square() * w).sum()
        n_c, n_k = n_c + w.sum(), n_k + w.sum()
    cons = cons / n_c.clamp_min(1.0)
    crit = crit / n_k.clamp_min(1.0)
    return {"consistency": cons, "critic": crit, "total": cons + crit}


def held_action_loss(
    model: DMPSModel,
    obs: torch.Tensor,
    held: torch.Tensor,
    target: torch.Tensor,
    valid: torch.Tensor,
    contrast_weight: float = 10.0,
) -> torch.Tensor:
    """Critic regression on counterfactual held actions (the quantity the correction differentiates).

    Args:
        obs: (S, O) observations; held: (S, K, A) actions held over the horizon.
        target: (S, K, H) ground-truth cost at steps 1..H when the agent holds that action
            (``Trainer.held_targets``); valid: (S, K, H) entries that exist.
        contrast_weight: weight of the regression on the differences between held actions.
    """
    z = model.encoder(obs)[:, None].expand(-1, held.shape[1], -1)
    preds = []
    for _ in range(target.shape[-1]):
        z = model.step(z, held)
        preds.append(model.critic(z)[..., 0])
    pred = torch.stack(preds, -1)  # (S, K, H)
    w = valid.float()
    n = w.sum().clamp_min(1.0)
    plain = ((pred - target).square() * w).sum() / n
    # The same regression on the differences between the held actions of one state (each step
    # centred over K): the part of the cost the action changes, which the correction follows.
    # It is small next to the cost itself, so the plain loss alone learns it slowly.
    centred = lambda x: x - x.mean(1, keepdim=True)  # noqa: E731
    contrast = ((centred(pred) - centred(target)).square() * w).sum() / n
    return plain + contrast_weight * contrast
