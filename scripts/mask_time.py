"""Times one AM-MAPPO action-mask call for dense scenes 8 s into their episodes, one thread.

    .venv/bin/python scripts/mask_time.py [--scenes 32] [--driver zero|am] [--steers -0.1,0,0.1] [--k K]
        [--horizon H] [--repeats N] [--against CHECKOUT]

Prints the median over the repeats, in ms. ``--driver`` says how the 8 s are driven: ``zero`` holds every
agent's spawn speed (the default), ``am`` lets the shipped AM-MAPPO (seed 0) drive, so the traffic has the
queues and the yielding of a trained policy. ``--against`` also loads ``CHECKOUT/controllers/action_mask.py``
(another version of the mask, e.g. a ``git worktree``), checks that both give the same masks, and alternates
their calls on the same scenes: it prints both medians and their ratio, which a busy machine disturbs less
than two separate runs (docs/BENCHMARKS.md). ``--steers`` replaces the vehicle steering set (the default is
the shipped one); ``--k`` and ``--horizon`` set ``MaskParams``.
"""

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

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
parser.add_argument("--scenes", type=int, default=32)
parser.add_argument("--driver", choices=("zero", "am"), default="zero")
parser.add_argument("--against", default="")
opt = parser.parse_args()

torch.set_num_threads(1)
if opt.steers:
    am.VEHICLE_STEERS = tuple(float(x) for x in opt.steers.split(","))
kw = {k: v for k, v in (("k_nearest", opt.k), ("horizon", opt.horizon)) if v is not None}
params = am.MaskParams(**kw)
cfg = SimConfig()
scenes = [generate("dense", 20_000_000 + k) for k in range(opt.scenes)]
policy = None
if opt.driver == "am":
    from dmps_verify.policies import MODELS_DIR, load_policy

    policy = load_policy(MODELS_DIR / "am" / "seed0")
    cfg = policy.cfg
env = IntersectionEnv(cfg, 10, 15)
obs = env.reset(scenes)
for _ in range(80):
    if policy is None:
        env.step(torch.zeros(opt.scenes, 25, 2), observe=False)
    else:
        obs = env.step(policy(env.batch, env.state, obs)).obs
masks = {"this": am.action_mask}
if opt.against:
    spec = importlib.util.spec_from_file_location("other_mask", Path(opt.against) / "controllers" / "action_mask.py")
    other = importlib.util.module_from_spec(spec)
    sys.modules["other_mask"] = other
    spec.loader.exec_module(other)
    other.VEHICLE_STEERS = am.VEHICLE_STEERS
    masks["against"] = lambda b, s, c, p: other.action_mask(b, s, c, other.MaskParams(**vars(p)))
    mine, theirs = (f(env.batch, env.state, cfg, params) for f in masks.values())
    if not all(torch.equal(x, y) for x, y in zip(mine, theirs, strict=True)):
        sys.exit(f"mask_time: the masks of this checkout and of {opt.against} differ on these scenes")
times = {name: [] for name in masks}
for _ in range(opt.repeats):
    for name, fn in masks.items():
        t0 = time.perf_counter()
        fn(env.batch, env.state, cfg, params)
        times[name].append(time.perf_counter() - t0)
median = {name: 1e3 * statistics.median(t) for name, t in times.items()}
line = (
    f"{params} steers {am.VEHICLE_STEERS}, {opt.scenes} scenes driven by {opt.driver}: "
    f"{int(env.state.active.sum())} active, median {median['this']:.1f} ms over {opt.repeats}"
)
if opt.against:
    line += f"; {opt.against}: {median['against']:.1f} ms (same masks), {median['against'] / median['this']:.2f}x this"
print(line)
