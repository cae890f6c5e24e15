"""The "arterial" intersection of DESIGN.md section 3: lanes, robot corridors, conflict points.

Every route is a straight segment ``p(s) = start + s * u`` parameterised by arc length
``s in [0, length]``, with ``u = (end - start) / length``. A robot travelling a corridor in
direction -1 starts at ``end``; its own arc length still runs from 0 upwards.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

LANE_WIDTH_M = 3.5
ROAD_HALF_LENGTH_M = 60.0
ROAD_EDGE_Y_M = 7.0


@dataclass(frozen=True)
class Segment:
    """A straight route parameterised by arc length."""

    name: str
    """Short identifier, e.g. ``E-inner`` or ``P-4``."""
    start_xy_m: tuple[float, float]
    """Start point (s = 0) in the world frame, m."""
    end_xy_m: tuple[float, float]
    """End point (s = length) in the world frame, m."""

    @property
    def length_m(self) -> float:
        return math.dist(self.start_xy_m, self.end_xy_m)

    @property
    def heading_rad(self) -> float:
        dx = self.end_xy_m[0] - self.start_xy_m[0]
        dy = self.end_xy_m[1] - self.start_xy_m[1]
        return math.atan2(dy, dx)

    def point(self, s_m: float) -> tuple[float, float]:
        f = s_m / self.length_m
        (x0, y0), (x1, y1) = self.start_xy_m, self.end_xy_m
        return (x0 + f * (x1 - x0), y0 + f * (y1 - y0))


@dataclass(frozen=True)
class Lane(Segment):
    """A vehicle lane; vehicles drive it from ``start`` to ``end``."""

    direction: int = 1
    """+1 eastbound (towards +x), -1 westbound."""

    @property
    def centre_y_m(self) -> float:
        return self.start_xy_m[1]


@dataclass(frozen=True)
class Corridor(Segment):
    """A robot corridor; travelled in either direction."""

    diagonal: bool = False


@dataclass(frozen=True)
class ConflictPoint:
    """Where two routes cross."""

    kind: str
    """``vehicle-robot`` (a lane crosses a corridor) or ``robot-robot``."""
    xy_m: tuple[float, float]
    a: str
    """Name of the first route (the lane for vehicle-robot points)."""
    b: str
    s_a_m: float
    """Arc length of the point along route ``a`` from its start, m."""
    s_b_m: float


def _intersect(p: Segment, q: Segment) -> tuple[float, float] | None:
    """Arc lengths (s_p, s_q) where two segments cross, or None."""
    (x0, y0), (x1, y1) = p.start_xy_m, p.end_xy_m
    (x2, y2), (x3, y3) = q.start_xy_m, q.end_xy_m
    rx, ry, qx, qy = x1 - x0, y1 - y0, x3 - x2, y3 - y2
    den = rx * qy - ry * qx
    if abs(den) < 1e-12:
        return None  # parallel
    t = ((x2 - x0) * qy - (y2 - y0) * qx) / den
    u = ((x2 - x0) * ry - (y2 - y0) * rx) / den
    if not (0.0 <= t <= 1.0 and 0.0 <= u <= 1.0):
        return None
    return t * p.length_m, u * q.length_m


@dataclass(frozen=True)
class IntersectionMap:
    """Lanes, corridors and the road surface; conflict points are derived from them."""

    lanes: tuple[Lane, ...]
    corridors: tuple[Corridor, ...]
    road_edge_y_m: float = ROAD_EDGE_Y_M
    """The road occupies |y| <= road_edge_y_m, m."""
    road_half_length_m: float = ROAD_HALF_LENGTH_M
    """The road spans |x| <= road_half_length_m, m."""

    def conflict_points(self) -> tuple[ConflictPoint, ...]:
        """Crossings of lane centre lines with corridors, and of corridors with each other."""
        points = []
        for lane, cor in itertools.product(self.lanes, self.corridors):
            hit = _intersect(lane, cor)
            if hit is not None:
                points.append(ConflictPoint("vehicle-robot", lane.point(hit[0]), lane.name, cor.name, *hit))
        for ca, cb in itertools.combinations(self.corridors, 2):
            hit = _intersect(ca, cb)
            if hit is not None:
                points.append(ConflictPoint("robot-robot", ca.point(hit[0]), ca.name, cb.name, *hit))
        return tuple(points)

    def route_tensors(self, dtype=torch.float32) -> dict[str, torch.Tensor]:
        """Lane and corridor parameters as tensors for the vectorised simulator.

        Returns a dict with ``lane_y`` (L,), ``lane_dir`` (L,), ``cor_start`` (C, 2),
        ``cor_unit`` (C, 2), ``cor_length`` (C,) and ``cor_heading`` (C,).
        """
        starts = torch.tensor([c.start_xy_m for c in self.corridors], dtype=torch.float64)
        ends = torch.tensor([c.end_xy_m for c in self.corridors], dtype=torch.float64)
        length = (ends - starts).norm(dim=-1)
        unit = (ends - starts) / length[:, None]
        return {
            "lane_y": torch.tensor([lane.centre_y_m for lane in self.lanes], dtype=dtype),
            "lane_dir": torch.tensor([lane.direction for lane in self.lanes], dtype=dtype),
            "cor_start": starts.to(dtype),
            "cor_end": ends.to(dtype),
            "cor_unit": unit.to(dtype),
            "cor_length": length.to(dtype),
            "cor_heading": torch.atan2(unit[:, 1], unit[:, 0]).to(dtype),
        }


def arterial_map() -> IntersectionMap:
    """The default scenario map of DESIGN.md section 3."""
    x0, x1 = -ROAD_HALF_LENGTH_M, ROAD_HALF_LENGTH_M
    lanes = (
        Lane("E-inner", (x0, -1.75), (x1, -1.75), direction=1),
        Lane("E-outer", (x0, -5.25), (x1, -5.25), direction=1),
        Lane("W-inner", (x1, 1.75), (x0, 1.75), direction=-1),
        Lane("W-outer", (x1, 5.25), (x0, 5.25), direction=-1),
    )
    corridors = tuple(Corridor(f"P{x:+d}", (float(x), -11.0), (float(x), 11.0)) for x in (-12, -4, 4, 12)) + (
        Corridor("D-up", (-11.0, -11.0), (11.0, 11.0), diagonal=True),
        Corridor("D-down", (-11.0, 11.0), (11.0, -11.0), diagonal=True),
    )
    return IntersectionMap(lanes=lanes, corridors=corridors)
