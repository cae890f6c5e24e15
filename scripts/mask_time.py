"""Times one AM-MAPPO action-mask call for 32 dense scenes 8 s into their episodes, one thread.

    .venv/bin/python scripts/mask_time.py [--steers -0.1,0,0.1] [--k K] [--horizon H] [--repeats N]

Prints the median over the repeats, in ms. ``--steers`` replaces the vehicle steering set (the default
is the shipped one); ``--k`` and ``--horizon`` set ``MaskParams``. Run with PYTHONPATH pointing at another
checkout to time its mask on the same scenes (docs/BENCHMARKS.md).
"""

import argparse
import statistics
import time

import torch

import controllers.action_mask as am
from sim.config import SimConfig
from sim.env import IntersectionEnv
from sim.scenario import generate

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--steers", default="")
parser.add_argument("--k", type=int, default=None)
parser.add_argument("--horizon", type=int, default=None)
parser.add_argument("--repeats", type=int, default=15)
opt = parser.parse_args()

torch.set_num_threads(1)
if opt.steers:
    am.VEHICLE_STEERS = tuple(float(x) for x in opt.steers.split(","))
kw = {k: v for k, v in (("k_nearest", opt.k), ("horizon", opt.horizon)) if v is not None}
params = am.MaskParams(**kw)
cfg = SimConfig()
env = IntersectionEnv(cfg, 10, 15)
env.reset([generate("dense", 20_000_000 + k) for k in range(32)])
for _ in range(80):
    env.step(torch.zeros(32, 25, 2), observe=False)
times = []
for _ in range(opt.repeats):
    t0 = time.perf_counter()
    am.action_mask(env.batch, env.state, cfg, params)
    times.append(time.perf_counter() - t0)
print(
    f"{params} steers {am.VEHICLE_STEERS}: {int(env.state.active.sum())} active, "
    f"median {1e3 * statistics.median(times):.1f} ms over {opt.repeats}"
)
