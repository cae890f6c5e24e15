"""Exact collision checks with python-fcl on the same boxes as the vectorised simulator.

Footprints are FCL objects centred on the plane z = 0, so 3D contact and distance equal 2D
overlap and distance. Two FCL pitfalls shape this module (both found by tests/test_geometry.py):
- Distance uses triangle meshes of the boxes (``BVHModel``, exact triangle tests): with the
  ``Box`` primitive, FCL's GJK distance is wrong for parallel faces (two 1 x 2 m boxes 2 m apart
  came back as 2.56 m).
- Overlap and continuous collision use the ``Box`` primitive: a mesh test only intersects
  triangles, so a box wholly inside another would be missed.
The two objects of a query get different heights (1.0 m and 1.5 m) so that no faces are
coplanar. FCL result objects are created fresh for every query (fcl #117, python-fcl #25).

- Discrete: ``fcl.collide`` and ``fcl.distance`` at one instant.
- Continuous (swept) between two poses of each box, over one step. The motion within the step is
  interpolated linearly in (x, y, heading). Two checks run and both are reported:
  1. FCL continuous collision, translation motion (``CCDM_TRANS``) with conservative
     advancement, on ``substeps`` sub-intervals, so the heading change inside each is small;
  2. dense discrete sampling of the same motion with ``samples`` instants.
  The swept result counts a contact when either finds one (FCL's CCD is known to miss contacts,
  fcl #555, and translation-only CCD ignores rotation inside a sub-interval).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import fcl
import numpy as np

HEIGHT_A_M, HEIGHT_B_M = 1.0, 1.5


def fcl_version() -> str:
    """Version of python-fcl, logged with every campaign."""
    try:
        from importlib.metadata import version

        return version("python-fcl")
    except Exception:  # pragma: no cover
        return "unknown"


def _transform(x: float, y: float, heading: float) -> fcl.Transform:
    half = 0.5 * heading
    quat = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])  # (w, x, y, z) about z
    return fcl.Transform(quat, np.array([x, y, 0.0]))


_FACES = np.array(
    [
        [0, 1, 3],
        [0, 3, 2],
        [4, 6, 7],
        [4, 7, 5],
        [0, 4, 5],
        [0, 5, 1],
        [2, 3, 7],
        [2, 7, 6],
        [0, 2, 6],
        [0, 6, 4],
        [1, 5, 7],
        [1, 7, 3],
    ]
)


def _box(half, height: float) -> fcl.Box:
    return fcl.Box(2.0 * float(half[0]), 2.0 * float(half[1]), height)


def _mesh(half, height: float) -> fcl.BVHModel:
    """A box as a triangle mesh: vertex k has signs (x, y, z) from the bits of k."""
    hx, hy, hz = float(half[0]), float(half[1]), 0.5 * height
    verts = np.array([[sx * hx, sy * hy, sz * hz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    mesh = fcl.BVHModel()
    mesh.beginModel(len(verts), len(_FACES))
    mesh.addSubModel(verts, _FACES)
    mesh.endModel()
    return mesh


def _object(pose, half, height: float, mesh: bool = False) -> fcl.CollisionObject:
    shape = _mesh(half, height) if mesh else _box(half, height)
    return fcl.CollisionObject(shape, _transform(float(pose[0]), float(pose[1]), float(pose[2])))


def overlap(pose_a, half_a, pose_b, half_b) -> bool:
    """Discrete FCL overlap of two boxes; poses are (x, y, heading)."""
    req, res = fcl.CollisionRequest(), fcl.CollisionResult()
    return fcl.collide(_object(pose_a, half_a, HEIGHT_A_M), _object(pose_b, half_b, HEIGHT_B_M), req, res) > 0


def distance(pose_a, half_a, pose_b, half_b) -> float:
    """FCL distance between two boxes (meaningful when they are disjoint)."""
    req, res = fcl.DistanceRequest(), fcl.DistanceResult()
    a = _object(pose_a, half_a, HEIGHT_A_M, mesh=True)
    b = _object(pose_b, half_b, HEIGHT_B_M, mesh=True)
    return float(fcl.distance(a, b, req, res))


def _lerp_pose(p0, p1, f: float) -> tuple[float, float, float]:
    dh = math.remainder(p1[2] - p0[2], 2.0 * math.pi)
    return (p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1]), p0[2] + f * dh)


@dataclass(frozen=True)
class SweptResult:
    """Outcome of a continuous check over one step."""

    collide: bool
    """A contact was found by either method."""
    fcl_ccd: bool
    """FCL's continuous collision found a contact."""
    sampled: bool
    """Dense discrete sampling found a contact."""
    time_of_contact: float
    """Earliest contact as a fraction of the step (1.0 when none)."""


def swept_collision(a0, a1, half_a, b0, b1, half_b, substeps: int = 8, samples: int = 64) -> SweptResult:
    """Continuous check between poses a0 -> a1 and b0 -> b1 (each (x, y, heading))."""
    toc_ccd = math.inf
    box_a, box_b = _box(half_a, HEIGHT_A_M), _box(half_b, HEIGHT_B_M)
    for k in range(substeps):
        f0, f1 = k / substeps, (k + 1) / substeps
        pa0, pa1 = _lerp_pose(a0, a1, f0), _lerp_pose(a0, a1, f1)
        pb0, pb1 = _lerp_pose(b0, b1, f0), _lerp_pose(b0, b1, f1)
        req = fcl.ContinuousCollisionRequest(
            ccd_motion_type=fcl.CCDMotionType.CCDM_TRANS,
            ccd_solver_type=fcl.CCDSolverType.CCDC_CONSERVATIVE_ADVANCEMENT,
        )
        res = fcl.ContinuousCollisionResult()
        fcl.continuousCollide(
            fcl.CollisionObject(box_a, _transform(*pa0)),
            _transform(*pa1),
            fcl.CollisionObject(box_b, _transform(*pb0)),
            _transform(*pb1),
            req,
            res,
        )
        if res.is_collide:
            toc_ccd = f0 + (f1 - f0) * float(res.time_of_contact)
            break
    toc_sampled = math.inf
    for k in range(samples + 1):
        f = k / samples
        if overlap(_lerp_pose(a0, a1, f), half_a, _lerp_pose(b0, b1, f), half_b):
            toc_sampled = f
            break
    toc = min(toc_ccd, toc_sampled)
    return SweptResult(
        collide=math.isfinite(toc),
        fcl_ccd=math.isfinite(toc_ccd),
        sampled=math.isfinite(toc_sampled),
        time_of_contact=toc if math.isfinite(toc) else 1.0,
    )


@dataclass(frozen=True)
class Contact:
    """One confirmed contact between agents i and j."""

    step: int
    """Index of the pose (discrete) or of the step's start pose (swept)."""
    i: int
    j: int
    kind: str
    """``discrete`` (overlap at a pose) or ``swept`` (contact between two poses only)."""
    time_of_contact: float
    """Fraction of the step for swept contacts; 0 for discrete ones."""
    fcl_ccd: bool
    sampled: bool


def check_trajectory(
    poses: np.ndarray, active: np.ndarray, half: np.ndarray, swept: bool = True, candidates=None
) -> list[Contact]:
    """Confirms contacts along a recorded trajectory with FCL.

    Args:
        poses: (T, N, 3) x, y, heading per step.
        active: (T, N) bool, the agent is on the map at that pose.
        half: (N, 2) half extents.
        swept: also check between consecutive poses for pairs active at both.
        candidates: optional iterable of (i, j) pairs to check; default all pairs.

    Returns:
        The contacts, discrete ones at every pose where they hold, swept ones where the motion
        between two poses touches although neither pose overlaps.
    """
    t_len, n = active.shape
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)] if candidates is None else list(candidates)
    found: list[Contact] = []
    for i, j in pairs:
        both = active[:, i] & active[:, j]
        for t in np.nonzero(both)[0]:
            if overlap(poses[t, i], half[i], poses[t, j], half[j]):
                found.append(Contact(int(t), i, j, "discrete", 0.0, False, True))
        if not swept:
            continue
        for t in np.nonzero(both[:-1] & both[1:])[0]:
            if overlap(poses[t, i], half[i], poses[t, j], half[j]) or overlap(
                poses[t + 1, i], half[i], poses[t + 1, j], half[j]
            ):
                continue
            # Cheap rejection: the swept discs cannot meet.
            reach = np.hypot(*half[i]) + np.hypot(*half[j])
            gap0 = np.hypot(*(poses[t, i, :2] - poses[t, j, :2]))
            move = np.hypot(*(poses[t + 1, i, :2] - poses[t, i, :2])) + np.hypot(
                *(poses[t + 1, j, :2] - poses[t, j, :2])
            )
            if gap0 > reach + move:
                continue
            r = swept_collision(poses[t, i], poses[t + 1, i], half[i], poses[t, j], poses[t + 1, j], half[j])
            if r.collide:
                found.append(Contact(int(t), i, j, "swept", r.time_of_contact, r.fcl_ccd, r.sampled))
    return found
