"""AM-MAPPO's action mask: the pruned disc test against a direct reference, and the road-edge check."""

import dataclasses

import pytest
import torch

from controllers.action_mask import (
    VEHICLE_BRAKE_INDEX,
    MaskParams,
    action_mask,
    disc_offsets,
    robot_actions,
    vehicle_actions,
)
from sim.config import SimConfig
from sim.dynamics import vehicle_step
from sim.env import IntersectionEnv
from sim.geometry import box_corners
from sim.map import ROAD_EDGE_Y_M
from sim.scenario import generate
from sim.sensors import nearest_partners


def reference_mask(batch, state, cfg, params):
    """Every ego disc against every partner disc at every checked step, positions formed explicitly,
    and the road edge from the exact box corners."""
    iv = batch.is_vehicle
    nv = int(iv.sum())
    off, rad = disc_offsets(iv, cfg)
    off, rad = off.to(state.pos_m.dtype), rad.to(state.pos_m.dtype)
    idx, ok = nearest_partners(state.pos_m, state.active, min(params.k_nearest, iv.numel() - 1))
    half = batch.half_extent_m.to(state.pos_m.dtype)
    out = []
    for rows, acts in ((range(nv), vehicle_actions()), (range(nv, iv.numel()), robot_actions())):
        acts = acts.to(state.pos_m.dtype)
        mask = torch.ones(state.pos_m.shape[0], len(rows), len(acts), dtype=torch.bool)
        for b in range(state.pos_m.shape[0]):
            for r, i in enumerate(rows):
                for a, (acc, steer) in enumerate(acts):
                    pos, hd, sp = state.pos_m[b, i], state.heading_rad[b, i], state.speed_mps[b, i]
                    for step in range(1, params.horizon + 1):
                        if i < nv:
                            pos, hd, sp = vehicle_step(
                                pos, hd, sp, acc, steer, cfg.vehicle.wheelbase_m, cfg.vehicle.speed_max_mps, cfg.dt_s
                            )
                        else:
                            v_next = (sp + acc * cfg.dt_s).clamp(0.0, cfg.robot.speed_max_mps)
                            pos = pos + 0.5 * (sp + v_next) * cfg.dt_s * torch.stack((hd.cos(), hd.sin()))
                            sp = v_next
                        if step % params.check_every:
                            continue
                        t = step * cfg.dt_s
                        if i < nv:
                            y = box_corners(pos, hd, half[i])[:, 1]
                            mask[b, r, a] &= bool(y.abs().max() <= ROAD_EDGE_Y_M - params.edge_margin_m)
                        e_disc = pos + off[i][:, None] * torch.stack((hd.cos(), hd.sin()))
                        for j, valid in zip(idx[b, i], ok[b, i], strict=True):
                            if not valid:
                                continue
                            h = state.heading_rad[b, j]
                            v = state.speed_mps[b, j] * torch.stack((h.cos(), h.sin()))
                            o_disc = state.pos_m[b, j] + v * t + off[j][:, None] * torch.stack((h.cos(), h.sin()))
                            gap = (e_disc[:, None] - o_disc[None]).norm(dim=-1)
                            if (gap < rad[i] + rad[j] + params.margin_m).any():
                                mask[b, r, a] = False
        out.append(mask)
    return out


def dense_state(steps: int, seeds=(20_000_000, 20_000_001), random_actions: bool = False):
    """Dense scenes after ``steps`` steps of zero actions (spawn speeds held) or of random ones (agents
    speeding up, braking and steering, so that partners are at every range and closing speed)."""
    env = IntersectionEnv(SimConfig(), 10, 15, dtype=torch.float64)
    env.reset([generate("dense", s) for s in seeds])
    gen = torch.Generator().manual_seed(steps)
    for _ in range(steps):
        a = torch.rand(len(seeds), 25, 2, generator=gen, dtype=torch.float64) * 2 - 1 if random_actions else 0.0
        env.step(torch.zeros(len(seeds), 25, 2, dtype=torch.float64) + a, observe=False)
    return env


@pytest.mark.parametrize(
    ("steps", "params", "random_actions"),
    [
        (60, MaskParams(), False),
        (110, MaskParams(), False),
        (110, MaskParams(horizon=12, k_nearest=6, margin_m=0.5), False),
        (90, MaskParams(), True),
        (140, MaskParams(horizon=16, check_every=3, margin_m=1.0), True),
    ],
)
def test_pruned_mask_equals_the_direct_reference(steps, params, random_actions):
    env = dense_state(steps, random_actions=random_actions)
    mv, mr = action_mask(env.batch, env.state, env.cfg, params)
    rv, rr = reference_mask(env.batch, env.state, env.cfg, params)
    assert torch.equal(mv, rv) and torch.equal(mr, rr)
    assert (~mv).any() and mv.any()  # the scenes are busy enough to forbid something


def test_road_edge_forbids_steering_off_the_road_and_keeps_straight():
    env = dense_state(1, seeds=(20_000_000,))
    state = env.state
    # vehicle 0 alone at full speed, in the outer eastbound lane (y = -5.25), heading straight
    active = torch.zeros_like(state.active)
    active[0, 0] = True
    state = dataclasses.replace(
        state,
        status=torch.where(active, 1, 0).to(state.status.dtype),
        pos_m=torch.where(active[..., None], torch.tensor([-30.0, -5.25], dtype=torch.float64), state.pos_m + 500.0),
        heading_rad=torch.zeros_like(state.heading_rad),
        speed_mps=torch.full_like(state.speed_mps, 13.89),
    )
    assert bool(state.active[0, 0]) and int(state.active.sum()) == 1
    mv, _ = action_mask(env.batch, state, env.cfg)
    acts = vehicle_actions()
    fast_right = (acts[:, 1] < -0.05) & (acts[:, 0] > 0)  # turning clockwise (towards y = -7) at speed
    straight = acts[:, 1] == 0
    assert not mv[0, 0, fast_right].any()
    assert mv[0, 0, straight].all()
    assert acts[VEHICLE_BRAKE_INDEX].tolist() == [-8.0, 0.0]
    no_edge = action_mask(env.batch, state, env.cfg, MaskParams(edge_margin_m=-100.0))[0]
    assert no_edge[0, 0].all()  # alone on the road: only the edge forbids anything
