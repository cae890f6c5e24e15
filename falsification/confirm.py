"""Exact confirmation of a campaign's collisions with python-fcl (``sim.fcl_check``).

For one recorded episode, every pair of slots is checked
- discretely, with ``fcl.collide`` on the exact boxes, at every step where both are on the map
  and the simulator's signed distance is under ``DISCRETE_GAP_M`` (a margin far above the float32
  error of the simulator's geometry, so FCL sees every pose the simulator could call a contact);
- continuously (swept) over every step where neither end pose overlaps but the boxes could meet
  in between. Along the linear (x, y, heading) interpolation of a step the centres' offset changes
  by f (dc_i - dc_j) and the rotations move no point by more than r |dtheta| (r the half-diagonal),
  so the gap shrinks by at most |dc_i - dc_j| + r_i |dtheta_i| + r_j |dtheta_j| within the step;
  only the steps whose starting gap is within that bound go to ``swept_collision`` (FCL's
  continuous check plus dense sampling). ``sim.fcl_check.check_trajectory``'s disc bound uses the
  absolute motions, which passes two vehicles side by side in adjacent lanes at every step, too
  slow for thousands of episodes; the relative motion does not.

Verdicts per episode:
- ``confirmed``: the simulator reported a collision and FCL finds a discrete contact;
- ``swept``: FCL finds contact only between steps (tunnelling the discrete simulator misses);
- ``unconfirmed``: the simulator reported a collision that FCL does not find (a geometry bug);
- ``missed``: FCL finds a discrete overlap the simulator did not report (a geometry bug too);
- ``clear``: neither finds anything.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from falsification.rollout import EpisodeRecord
from sim.fcl_check import overlap, swept_collision
from sim.geometry import signed_distance, wrap_angle

DISCRETE_GAP_M = 0.05
"""Poses whose simulated signed distance is under this are checked discretely with FCL, m."""
SWEEP_SAMPLES = 64
"""Instants after the start at which ``swept_depth_m`` samples one step's motion (``swept_collision``'s own)."""


def swept_depth_m(a0, a1, half_a, b0, b1, half_b, samples: int = SWEEP_SAMPLES) -> float:
    """Minimum exact signed distance between two boxes over one step's motion, each pose interpolated
    linearly in (x, y, heading) as ``sim.fcl_check.swept_collision`` does, at ``samples`` + 1 instants."""
    f = torch.linspace(0.0, 1.0, samples + 1, dtype=torch.float64)[:, None]

    def path(p0, p1):
        p0, p1 = torch.as_tensor(p0, dtype=torch.float64), torch.as_tensor(p1, dtype=torch.float64)
        d = p1 - p0
        d[2] = wrap_angle(d[2])
        return p0 + f * d  # (S + 1, 3)

    pa, pb = path(a0, a1), path(b0, b1)
    ha = torch.as_tensor(half_a, dtype=torch.float64).expand(len(f), 2)
    hb = torch.as_tensor(half_b, dtype=torch.float64).expand(len(f), 2)
    return float(signed_distance(pa[:, :2], pa[:, 2], ha, pb[:, :2], pb[:, 2], hb).min())


@dataclass(frozen=True)
class Contact:
    """One FCL contact between two agents (scenario indices, not slots)."""

    step: int
    """Pose index (discrete), or the index of the step's start pose (swept)."""
    agent_i: int
    agent_j: int
    pair: str
    """``vehicle-vehicle``, ``vehicle-robot`` or ``robot-robot``."""
    kind: str
    """``discrete`` or ``swept``."""
    time_of_contact: float
    """Fraction of the step for swept contacts, 0 for discrete ones."""
    depth_m: float
    """Exact signed distance (``sim.geometry``, float64) at the contact: at the pose for a discrete
    one; for a swept one the minimum over the step's motion sampled at ``SWEEP_SAMPLES`` + 1 instants
    (negative: that deep an overlap; positive: only FCL's translation-only sweep found the contact)."""
    fcl_ccd: bool
    """FCL's continuous check found it (swept contacts; False for discrete ones)."""
    sampled: bool
    """Dense sampling of the motion found it (swept contacts; True for discrete ones)."""

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Confirmation:
    verdict: str
    contacts: tuple[Contact, ...]
    """The first contact of each pair and kind."""

    def to_json(self) -> dict:
        return {"verdict": self.verdict, "contacts": [c.to_json() for c in self.contacts]}


def _pair_name(iv_i: bool, iv_j: bool) -> str:
    if iv_i and iv_j:
        return "vehicle-vehicle"
    return "robot-robot" if not (iv_i or iv_j) else "vehicle-robot"


def confirm(rec: EpisodeRecord) -> Confirmation:
    """FCL's discrete and swept checks of one episode (module doc)."""
    p64 = rec.poses.astype(np.float64)
    on = rec.on_map
    radius = np.hypot(rec.half[:, 0], rec.half[:, 1]).astype(np.float64)
    dpos = np.diff(p64[..., :2], axis=0)  # (T-1, N, 2)
    dhead = np.abs(np.remainder(np.diff(p64[..., 2], axis=0) + math.pi, 2 * math.pi) - math.pi)
    turn = radius * dhead  # (T-1, N): the most a point of the box moves by the rotation in the step
    closing = np.linalg.norm(dpos[:, :, None] - dpos[:, None, :], axis=-1) + turn[:, :, None] + turn[:, None, :]
    # Broad phase: the circumscribed discs bound the signed distance from below, so a pair whose discs
    # never come within reach of either check is skipped; the exact distance is computed for the rest.
    both = on[:, :, None] & on[:, None, :]  # (T, N, N)
    gap_lb = np.linalg.norm(p64[:, :, None, :2] - p64[:, None, :, :2], axis=-1) - radius[:, None] - radius[None, :]
    near = both & (gap_lb < DISCRETE_GAP_M)
    near[:-1] |= both[:-1] & both[1:] & (gap_lb[:-1] <= closing)
    iu, ju = np.nonzero(np.triu(near.any(0), 1))
    pt, half = torch.from_numpy(p64), torch.from_numpy(rec.half.astype(np.float64))
    ii, jj = torch.from_numpy(iu), torch.from_numpy(ju)
    sd_pairs = signed_distance(
        pt[:, ii, :2],
        pt[:, ii, 2],
        half[ii].expand(len(pt), -1, 2),
        pt[:, jj, :2],
        pt[:, jj, 2],
        half[jj].expand(len(pt), -1, 2),
    ).numpy()  # (T, P)
    contacts: list[Contact] = []
    discrete_any = False
    for k, (i, j) in enumerate(zip(iu, ju, strict=True)):
        pair_on = both[:, i, j]
        sd = sd_pairs[:, k]
        name = _pair_name(bool(rec.is_vehicle[i]), bool(rec.is_vehicle[j]))
        ai, aj = int(rec.slot_agent[i]), int(rec.slot_agent[j])
        hits = [
            t
            for t in np.nonzero(pair_on & (sd < DISCRETE_GAP_M))[0]
            if overlap(rec.poses[t, i], rec.half[i], rec.poses[t, j], rec.half[j])
        ]
        if hits:
            discrete_any = True
            contacts.append(Contact(int(hits[0]), ai, aj, name, "discrete", 0.0, float(sd[hits[0]]), False, True))
        hit_set = set(int(t) for t in hits)
        steps = pair_on[:-1] & pair_on[1:] & (sd[:-1] <= closing[:, i, j])
        for t in np.nonzero(steps)[0]:
            if int(t) in hit_set or int(t) + 1 in hit_set:
                continue
            p_i, p_j = rec.poses[t : t + 2, i], rec.poses[t : t + 2, j]
            r = swept_collision(p_i[0], p_i[1], rec.half[i], p_j[0], p_j[1], rec.half[j])
            if r.collide:
                depth = swept_depth_m(p_i[0], p_i[1], rec.half[i], p_j[0], p_j[1], rec.half[j])
                contacts.append(Contact(int(t), ai, aj, name, "swept", r.time_of_contact, depth, r.fcl_ccd, r.sampled))
                break
    if rec.collided:
        verdict = "confirmed" if discrete_any else "unconfirmed"
    elif discrete_any:
        verdict = "missed"
    else:
        verdict = "swept" if contacts else "clear"
    return Confirmation(verdict, tuple(contacts))
