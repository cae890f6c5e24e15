"""Whether the agent a policy hits was in its object list, and what its safety layer saw, before the hit.

    .venv/bin/python scripts/collision_partner_diag.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S]

Runs the deterministic policy and, for every collision, finds the partner (the other agent that
collides in the same step with the most negative signed distance). For each collided agent and for
each look-back (0.5, 1, 2, 3 s before the hit) it reports how often the partner was in the agent's
object list (the ``k_nearest`` listed agents, ranked as the checkpoint's ``object_ranking``), and, for
a DMPS checkpoint, the learned trajectory cost C of the nominal action and the size of the
correction; also the agent's speed and (continuous variants) its nominal acceleration command in
normalised units (-1: full braking). Split by the pair's classes (a vehicle hitting a robot, a robot
hit by a vehicle, ...). A diagnostic for docs/RESULTS.md.
"""

from collections import defaultdict

import torch
from diag_args import checkpoint_parser

from controllers.variants import variant_spec
from dmps_verify.policies import load_policy
from dmps_verify.simulate import scenarios_for
from sim.env import IntersectionEnv
from sim.geometry import signed_distance
from sim.sensors import nearest_partners
from sim.state import COLLIDED

LOOKBACK_S = (0.5, 1.0, 2.0, 3.0)

parser = checkpoint_parser(__doc__)
opt = parser.parse_args()
pol = load_policy(opt.folder)
cfg = pol.cfg
uses_model = variant_spec(pol.variant).uses_dmps_model
scenarios = scenarios_for(opt.density, opt.episodes, opt.seed0)
n_v = max(len(s.vehicles) for s in scenarios)
n_r = max(len(s.robots) for s in scenarios)
env = IntersectionEnv(cfg, n_v, n_r)
obs = env.reset(scenarios)
b, n = env.state.status.shape
k = min(cfg.k_nearest, n - 1)
listed, active, cost, push, status, pos, head = [], [], [], [], [], [], []
speed, command = [], []
with torch.no_grad():
    while not bool(env.done().all()):
        st = env.state
        vel = st.speed_mps[..., None] * torch.stack((torch.cos(st.heading_rad), torch.sin(st.heading_rad)), -1)
        rank_vel = vel if cfg.object_ranking == "approach" else None
        idx, valid = nearest_partners(st.pos_m, st.active, k, cfg.object_range_m, rank_vel)
        listed.append(torch.where(valid, idx, -1))
        speed.append(st.speed_mps.clone())
        active.append(st.active.clone())
        action = pol(env.batch, st, obs)
        if not variant_spec(pol.variant).discrete:
            command.append(pol.nominal(obs, n_v)[..., 0])
        if uses_model:
            nominal = pol.nominal(obs, n_v)
            cost.append(pol.agents.dmps.trajectory_cost(obs, nominal))
            if pol.last_correction is not None:
                push.append((pol.last_correction.corrected - nominal).norm(dim=-1))
        res = env.step(action)
        obs = res.obs
        status.append(env.state.status.clone())
        pos.append(env.state.pos_m.clone())
        head.append(env.state.heading_rad.clone())

status_t = torch.stack(status)  # (T, B, N): after step t
listed_t = torch.stack(listed)  # (T, B, N, k): before step t
active_t = torch.stack(active)  # (T, B, N): before step t
half = env.batch.half_extent_m
is_v = env.batch.is_vehicle
kinds = {(True, False): "vehicle hits robot", (False, True): "robot hit by vehicle"}
kinds |= {(True, True): "vehicle-vehicle", (False, False): "robot-robot"}
stats: dict[str, dict] = defaultdict(lambda: defaultdict(list))
for bi in range(b):
    for i in range(n):
        hit = (status_t[:, bi, i] == COLLIDED).nonzero()
        if not len(hit):
            continue
        t = int(hit[0])
        others = [j for j in range(n) if j != i and int(status_t[t, bi, j]) == COLLIDED and bool(active_t[t, bi, j])]
        if not others:
            continue
        ego = (pos[t][bi, i][None], head[t][bi, i][None], half[i][None])
        sd = signed_distance(*ego, pos[t][bi, others], head[t][bi, others], half[others])
        j = others[int(sd.argmin())]
        s = stats[kinds[(bool(is_v[i]), bool(is_v[j]))]]
        s["count"].append(1)
        for back in LOOKBACK_S:
            tb = t - int(round(back / cfg.dt_s))
            if tb < 0 or not bool(active_t[tb, bi, i]):
                continue
            s[f"listed {back}"].append(float(j in listed_t[tb, bi, i].tolist()))
            if cost:
                s[f"C {back}"].append(float(cost[tb][bi, i]))
            if push:
                s[f"push {back}"].append(float(push[tb][bi, i]))
            s[f"speed {back}"].append(float(speed[tb][bi, i]))
            if command:
                s[f"command {back}"].append(float(command[tb][bi, i]))

print(f"{opt.folder} {opt.density}, {opt.episodes} episodes from seed {opt.seed0}, ", end="")
print(f"k {cfg.k_nearest}, {cfg.object_ranking}")
for kind, s in sorted(stats.items()):
    parts = []
    for back in LOOKBACK_S:
        vals = s.get(f"listed {back}", [])
        if not vals:
            continue
        part = f"{back:.1f} s: listed {100 * sum(vals) / len(vals):.0f}%"
        if s.get(f"C {back}"):
            c = torch.tensor(s[f"C {back}"])
            part += f", C median {c.median():.3f}"
        if s.get(f"push {back}"):
            p = torch.tensor(s[f"push {back}"])
            part += f", push median {p.median():.3f}"
        part += f", speed median {torch.tensor(s[f'speed {back}']).median():.2f} m/s"
        if s.get(f"command {back}"):
            c = torch.tensor(s[f"command {back}"])
            part += f", accel command median {c.median():+.2f} (at -1: {100 * (c <= -0.999).float().mean():.0f}%)"
        parts.append(part)
    print(f"  {kind} ({len(s['count'])} agents): " + "; ".join(parts))
