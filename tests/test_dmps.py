"""The DMPS safety layer: gradient through the unroll, bounds, alpha = 0, training losses."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from controllers.dmps import DMPSConfig, DMPSModel, correct, cost_and_grad, dmps_losses

D = torch.float64


def _model(horizon=10, latent=16, seed=0, dtype=D):
    torch.manual_seed(seed)
    return DMPSModel(DMPSConfig(obs_dim=12, latent_dim=latent, hidden_dim=16, horizon=horizon)).to(dtype)


def test_gradient_matches_finite_differences_float64():
    model = _model()
    obs = torch.randn(5, 12, dtype=D)
    a = (torch.rand(5, 2, dtype=D) * 2 - 1).requires_grad_(True)
    # dC/da through the H-step unroll against central finite differences.
    assert torch.autograd.gradcheck(lambda x: model.trajectory_cost(obs, x), (a,), eps=1e-6, atol=1e-7)
    _, grad, steps = cost_and_grad(model, obs, a.detach())  # the default (adjoint) path
    assert steps.shape == (5, 10)
    eps = 1e-6
    for i in range(2):
        e = torch.zeros_like(a)
        e[:, i] = eps
        fd = (model.trajectory_cost(obs, a.detach() + e) - model.trajectory_cost(obs, a.detach() - e)) / (2 * eps)
        assert torch.allclose(grad[:, i], fd, atol=1e-7)


@pytest.mark.parametrize("method", ["forward", "adjoint"])
@pytest.mark.parametrize("horizon", [1, 10, 20])
def test_fast_gradients_equal_autograd(method, horizon):
    model = _model(horizon=horizon)
    obs, a = torch.randn(60, 12, dtype=D), torch.rand(60, 2, dtype=D) * 2 - 1
    mask = torch.tensor([1.0, 0.0], dtype=D)
    c1, g1, s1 = cost_and_grad(model, obs, a, mask, method="autograd")
    c2, g2, s2 = cost_and_grad(model, obs, a, mask, method=method)
    assert torch.allclose(c1, c2, atol=1e-12) and torch.allclose(s1, s2, atol=1e-12)
    assert torch.allclose(g1, g2, atol=1e-10)
    assert (g2[:, 1] == 0).all() and (g2[:, 0] != 0).all()
    if horizon > 1:  # the maximising step varies over the agents, so the backward pass is exercised at several
        assert s1.argmax(-1).unique().numel() > 1
    # Batched over (B, N) leading dimensions, and a single unbatched agent.
    obs3, a3 = obs.reshape(6, 10, 12), a.reshape(6, 10, 2)
    c3, g3, s3 = cost_and_grad(model, obs3, a3, mask, method=method)
    assert c3.shape == (6, 10) and s3.shape == (6, 10, horizon)
    assert torch.allclose(g3, g1.reshape(6, 10, 2), atol=1e-10)
    c4, g4, _ = cost_and_grad(model, obs[0], a[0], mask, method=method)
    assert c4.shape == () and g4.shape == (2,) and torch.allclose(g4, g1[0], atol=1e-10)


def test_alpha_zero_is_identity():
    model = _model()
    obs, a = torch.randn(7, 12, dtype=D), torch.rand(7, 2, dtype=D) * 2 - 1
    res = correct(model, obs, a, alpha=0.0)
    assert torch.equal(res.corrected, a)
    assert (res.grad != 0).any()  # the gradient itself is not trivially zero


@settings(max_examples=200)
@given(
    seed=st.integers(0, 10_000),
    alpha=st.floats(0.0, 100.0),
    a0=st.floats(-1.0, 1.0),
    a1=st.floats(-1.0, 1.0),
    scale=st.floats(0.1, 10.0),
)
def test_correction_stays_in_bounds(seed, alpha, a0, a1, scale):
    model = _model(seed=seed % 7)
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(3, 12, generator=g, dtype=D) * scale
    a = torch.tensor([[a0, a1]] * 3, dtype=D)
    res = correct(model, obs, a, alpha=alpha)
    assert (res.corrected >= -1).all() and (res.corrected <= 1).all()
    # A robot uses only the first component: the second is left exactly as it was.
    mask = torch.tensor([1.0, 0.0], dtype=D)
    res = correct(model, obs, a, mask=mask, alpha=alpha)
    assert torch.equal(res.corrected[:, 1], a[:, 1])
    assert (res.grad[:, 1] == 0).all()


def test_descent_lowers_cost_for_small_alpha():
    model = _model()
    obs, a = torch.randn(50, 12, dtype=D), torch.rand(50, 2, dtype=D) * 1.6 - 0.8
    res = correct(model, obs, a, alpha=1e-3)
    after = model.trajectory_cost(obs, res.corrected)
    moved = res.grad.norm(dim=-1) > 1e-8
    assert (after[moved] < res.cost[moved]).all()


def test_horizon_one_and_losses_train():
    model = _model(horizon=3, dtype=torch.float32, latent=8)
    t, m = 20, 6
    obs = torch.randn(t + 4, m, 12)
    acts = torch.rand(t + 3, m, 2) * 2 - 1
    target = torch.rand(t + 4, m)
    valid = torch.ones(t + 4, m, dtype=torch.bool)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        loss = dmps_losses(model, obs, acts, target, valid)
        first = first if first is not None else float(loss["total"].detach())
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
    assert float(loss["total"].detach()) < 0.5 * first
    assert model.step_costs(obs[0], acts[0], horizon=1).shape == (m, 1)
