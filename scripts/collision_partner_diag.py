"""Whether the agent a policy hits was in its object list, and what its safety layer saw, before the hit.

    .venv/bin/python scripts/collision_partner_diag.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S]

Runs the deterministic policy and, for every collision, finds the partner (the other agent that
collides in the same step with the most negative signed distance). For each collided agent and for
each look-back (0.5, 1, 2, 3 s before the hit) it reports how often the partner was in the agent's
object list (the ``k_nearest`` listed agents, ranked as the checkpoint's ``object_ranking``), the
agent's speed and (continuous variants) its nominal acceleration command in normalised units (-1: full
braking). For a DMPS checkpoint also: the learned trajectory cost C of the nominal action, the size of
the correction, the simulator's own cost of holding the nominal action and of braking fully over the
model's horizon (the critic's training target, the others on their recorded paths) against the learned
C of both, and the learned dC/d(accel). Split by the pair's classes (a vehicle hitting a robot, a robot
hit by a vehicle, ...). A diagnostic for docs/RESULTS.md.
"""

from collections import defaultdict

import torch
from diag_args import checkpoint_parser

from controllers.dmps import cost_and_grad
from controllers.variants import variant_spec
from dmps_verify.policies import load_policy
from dmps_verify.simulate import scenarios_for
from dmps_verify.train import held_action_costs
from sim.env import IntersectionEnv
from sim.geometry import signed_distance
from sim.sensors import nearest_partners
from sim.spaces import denormalize_action, slot_action_bounds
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
before = []  # (obs, state) before each step, for the held-action ground truth of DMPS checkpoints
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
            nominal = pol.nominal(obs, n_v)
            command.append(nominal[..., 0])
        if uses_model:
            before.append((obs, nominal, st.pos_m.clone(), st.heading_rad.clone(), st.s_m.clone()))
            cost.append(pol.agents.dmps.trajectory_cost(obs, nominal))
            if pol.last_correction is not None:
                push.append((pol.last_correction.corrected - nominal).norm(dim=-1))
        res = env.step(action)
        obs = res.obs
        status.append(env.state.status.clone())
        pos.append(env.state.pos_m.clone())
        head.append(env.state.heading_rad.clone())

status_t = torch.stack(status)  # (T, B, N): after step t
low, high = slot_action_bounds(cfg, env.batch.is_vehicle, obs.dtype)
slots = torch.arange(n)


def held_fidelity(bi: int, i: int, tb: int) -> dict[str, float]:
    """The learned cost against the simulator's held-action cost (the critic's training target,
    ``dmps_verify.train.held_action_costs``, the others on their recorded paths) at step tb of agent i, for
    its nominal action and for full braking (steering kept), and the learned dC/d(accel) at the nominal."""
    o, nominal, p_all, h_all, s_all = before[tb]
    a = nominal[bi, i]
    held = torch.stack((a, torch.stack((torch.tensor(-1.0, dtype=a.dtype), a[1]))))  # (2, 2)
    phys = denormalize_action(held, low[i], high[i])[None]  # (1, 2, 2)
    ego = {"pos": p_all[bi, i][None], "heading": h_all[bi, i][None], "speed": speed[tb][bi, i][None]}
    ego |= {"s": s_all[bi, i][None], "entry": env.batch.entry_xy_m[bi, i][None]}
    ego["route_heading"] = env.batch.route_heading_rad[bi, i][None]

    def others_at(step: int):
        tk = tb + step
        if tk >= len(before):
            return p_all[bi][None], h_all[bi][None], torch.zeros(1, n, dtype=torch.bool), torch.tensor([False])
        present = active_t[tk, bi] & (slots != i)
        return before[tk][2][bi][None], before[tk][3][bi][None], present[None], torch.tensor([True])

    model = pol.agents.dmps
    h = model.cfg.horizon
    target, ok = held_action_costs(cfg, env.batch, torch.tensor([i]), ego, phys, others_at, h, pol.args.held_cost)
    true_c = torch.where(ok, target, 0.0).amax(-1)[0]  # (2,)
    with torch.no_grad():
        learned = model.trajectory_cost(o[bi, i][None].expand(2, -1), held)
    mask = (high[i] > low[i]).to(a.dtype)
    _, grad, _ = cost_and_grad(model, o[bi, i][None], a[None], mask[None])
    return {
        "true C nominal": float(true_c[0]),
        "true C brake": float(true_c[1]),
        "learned C nominal": float(learned[0]),
        "learned C brake": float(learned[1]),
        "learned dC/da": float(grad[0, 0]),
    }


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
            if before:
                for name, value in held_fidelity(bi, i, tb).items():
                    s[f"{name} {back}"].append(value)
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
        for name in ("true C nominal", "true C brake", "learned C nominal", "learned C brake", "learned dC/da"):
            if s.get(f"{name} {back}"):
                part += f", {name} median {torch.tensor(s[f'{name} {back}']).median():.3f}"
        parts.append(part)
    print(f"  {kind} ({len(s['count'])} agents): " + "; ".join(parts))
