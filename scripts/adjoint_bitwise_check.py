"""Checks that this checkout's DMPS adjoint gives the same cost, gradient and per-step costs as another version of
``controllers/dmps.py``, on the shipped DMPS-MAPPO model, over 150 steps of 64 dense evaluation scenes (scripted
traffic) with random actions:

- in float32, the simulator's and the evaluation's dtype, bitwise;
- in float64 to 1e-12 relative (and 1e-15 absolute). MKL's float64 matrix product picks its kernel by the output's
  width, so splitting one product into two column blocks moves the last bit or two; its float32 product does not.

Exits 1 on any float32 difference or any float64 difference over that. For a change to the adjoint that should not
change a result, such as the one that stepped u and v in place:

    git show HEAD:controllers/dmps.py > /tmp/old_dmps.py
    # edit controllers/dmps.py
    .venv/bin/python scripts/adjoint_bitwise_check.py /tmp/old_dmps.py
"""

import importlib.util
import sys

import torch

from controllers import dmps as new
from controllers.scripted import scripted_action
from dmps_verify.policies import default_policy
from dmps_verify.simulate import scenarios_for
from sim.env import IntersectionEnv

STEPS, SCENES = 150, 64

spec = importlib.util.spec_from_file_location("old_dmps", sys.argv[1])
old = importlib.util.module_from_spec(spec)
sys.modules["old_dmps"] = old  # its dataclasses look their module up there
spec.loader.exec_module(old)

torch.set_num_threads(2)
pol = default_policy()
model, cfg = pol.agents.dmps, pol.cfg
env = IntersectionEnv(cfg)
obs = env.reset(scenarios_for("dense", SCENES, 10_000_000))
gen = torch.Generator().manual_seed(0)
differ32, differ64, worst64 = 0, 0, 0.0
for _ in range(STEPS):
    a = torch.rand(obs.shape[:-1] + (2,), generator=gen) * 2 - 1
    for dtype in (torch.float32, torch.float64):
        m = model.to(dtype)
        before = old._cost_and_grad_adjoint(m, obs.to(dtype), a.to(dtype), None)
        after = new._cost_and_grad_adjoint(m, obs.to(dtype), a.to(dtype), None)
        for x, y in zip(before, after, strict=True):
            if dtype == torch.float32:
                differ32 += not torch.equal(x, y)
            else:
                differ64 += not torch.allclose(x, y, rtol=1e-12, atol=1e-15)
                worst64 = max(worst64, float((x - y).abs().max()))
    model.to(torch.float32)
    obs = env.step(scripted_action(env.batch, env.state, cfg)).obs
n = STEPS * 3
print(
    f"latent {model.cfg.latent_dim}, H = {model.cfg.horizon}, {STEPS} steps x {SCENES} dense scenes: "
    f"float32 {differ32} of {n} outputs differ (bitwise); float64 {differ64} of {n} over 1e-12 relative, "
    f"largest difference {worst64:.3g}"
)
sys.exit(1 if differ32 or differ64 else 0)
