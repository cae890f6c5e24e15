"""Checks that this checkout's DMPS adjoint gives bitwise the same cost, gradient and per-step costs as another
version of ``controllers/dmps.py``, on the shipped DMPS-MAPPO model, in float32 and float64, over 150 steps of 64
dense evaluation scenes (scripted traffic) with random actions. Exits 1 on any difference. For a change to the
adjoint that should not change a single bit (such as ``docs/patches/adjoint_inplace.diff``):

    git show HEAD:controllers/dmps.py > /tmp/old_dmps.py
    git apply docs/patches/adjoint_inplace.diff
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
differ = 0
for _ in range(STEPS):
    a = torch.rand(obs.shape[:-1] + (2,), generator=gen) * 2 - 1
    for dtype in (torch.float32, torch.float64):
        m = model.to(dtype)
        before = old._cost_and_grad_adjoint(m, obs.to(dtype), a.to(dtype), None)
        after = new._cost_and_grad_adjoint(m, obs.to(dtype), a.to(dtype), None)
        differ += sum(not torch.equal(x, y) for x, y in zip(before, after, strict=True))
    model.to(torch.float32)
    obs = env.step(scripted_action(env.batch, env.state, cfg)).obs
print(
    f"latent {model.cfg.latent_dim}, H = {model.cfg.horizon}: {STEPS} steps x {SCENES} dense scenes x 2 dtypes, "
    f"{differ} outputs differ"
)
sys.exit(1 if differ else 0)
