"""Exact 2D geometry of oriented boxes, vectorised over leading dimensions.

A box is its centre ``(..., 2)``, heading ``(...)`` in radians and half extents ``(..., 2)``
(half length along the heading, half width across it).

Separating-axis theorem (Gottschalk et al., 1996, in 2D): two convex polygons are disjoint
iff their projections are disjoint on some edge normal of either polygon. For boxes those are
the four unit axes ``u_A, v_A, u_B, v_B``. On axis ``n`` the gap is

    g(n) = |d . n| - (hx_A |u_A . n| + hy_A |v_A . n|) - (hx_B |u_B . n| + hy_B |v_B . n|)

with ``d`` the centre offset. The boxes overlap iff ``g(n) < 0`` on all four axes.

Signed distance: for disjoint boxes the Euclidean distance, which for two convex polygons is
reached at a vertex of one of them, so it is the minimum over the eight vertex-to-box
distances. For overlapping boxes it is minus the penetration depth, the smallest translation
that separates them; for convex polygons that translation lies along an edge normal, so it is
``max_n g(n)`` (negative).
"""

from __future__ import annotations

import math

import torch

# Corner signs in the box frame, counter-clockwise from front-left.
_CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))


def wrap_angle(angle_rad: torch.Tensor) -> torch.Tensor:
    """Wraps angles to [-pi, pi)."""
    return torch.remainder(angle_rad + math.pi, 2.0 * math.pi) - math.pi


def box_corners(centre: torch.Tensor, heading: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Corners of oriented boxes, counter-clockwise.

    Args:
        centre: (..., 2) box centres in m.
        heading: (...) headings in rad.
        half: (..., 2) half length and half width in m.

    Returns:
        (..., 4, 2) corner positions in m.
    """
    c, s = torch.cos(heading), torch.sin(heading)
    signs = torch.tensor(_CORNER_SIGNS, dtype=centre.dtype, device=centre.device)  # (4, 2)
    lx = signs[:, 0] * half[..., None, 0]  # (..., 4)
    ly = signs[:, 1] * half[..., None, 1]
    x = centre[..., None, 0] + c[..., None] * lx - s[..., None] * ly
    y = centre[..., None, 1] + s[..., None] * lx + c[..., None] * ly
    return torch.stack((x, y), dim=-1)


def _axes(heading: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    c, s = torch.cos(heading), torch.sin(heading)
    return c, s, -s, c  # u = (c, s), v = (-s, c)


def sat_gaps(
    centre_a: torch.Tensor,
    heading_a: torch.Tensor,
    half_a: torch.Tensor,
    centre_b: torch.Tensor,
    heading_b: torch.Tensor,
    half_b: torch.Tensor,
) -> torch.Tensor:
    """Projection gaps on the four separating axes, broadcasting A against B.

    Returns:
        (..., 4) gaps in m; the boxes overlap iff all four are negative.
    """
    uax, uay, vax, vay = _axes(heading_a)
    ubx, uby, vbx, vby = _axes(heading_b)
    dx = centre_b[..., 0] - centre_a[..., 0]
    dy = centre_b[..., 1] - centre_a[..., 1]
    # Cosines between the axes of A and B: R[i][j] = a_i . b_j.
    r_uu = uax * ubx + uay * uby
    r_uv = uax * vbx + uay * vby
    r_vu = vax * ubx + vay * uby
    r_vv = vax * vbx + vay * vby
    hxa, hya = half_a[..., 0], half_a[..., 1]
    hxb, hyb = half_b[..., 0], half_b[..., 1]
    a_uu, a_uv, a_vu, a_vv = r_uu.abs(), r_uv.abs(), r_vu.abs(), r_vv.abs()
    g_ua = (dx * uax + dy * uay).abs() - hxa - (hxb * a_uu + hyb * a_uv)
    g_va = (dx * vax + dy * vay).abs() - hya - (hxb * a_vu + hyb * a_vv)
    g_ub = (dx * ubx + dy * uby).abs() - hxb - (hxa * a_uu + hya * a_vu)
    g_vb = (dx * vbx + dy * vby).abs() - hyb - (hxa * a_uv + hya * a_vv)
    return torch.stack((g_ua, g_va, g_ub, g_vb), dim=-1)


def boxes_overlap(centre_a, heading_a, half_a, centre_b, heading_b, half_b) -> torch.Tensor:
    """True where the boxes' interiors intersect (broadcasting A against B)."""
    return sat_gaps(centre_a, heading_a, half_a, centre_b, heading_b, half_b).amax(dim=-1) < 0.0


def _points_to_box_distance(
    points: torch.Tensor, centre: torch.Tensor, heading: torch.Tensor, half: torch.Tensor
) -> torch.Tensor:
    """Distance from points (..., K, 2) to the solid boxes (...); zero inside. Returns (..., K)."""
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    px = points[..., 0] - centre[..., None, 0]
    py = points[..., 1] - centre[..., None, 1]
    lx = (c * px + s * py).abs() - half[..., None, 0]
    ly = (-s * px + c * py).abs() - half[..., None, 1]
    return torch.hypot(lx.clamp_min(0.0), ly.clamp_min(0.0))


def signed_distance(centre_a, heading_a, half_a, centre_b, heading_b, half_b) -> torch.Tensor:
    """Exact signed distance between oriented boxes (broadcasting A against B), in m.

    Positive: the Euclidean distance between the footprints. Negative: minus the penetration
    depth. See the module docstring for the derivation.
    """
    shape = torch.broadcast_shapes(centre_a.shape[:-1], heading_a.shape, centre_b.shape[:-1], heading_b.shape)
    ca, ha, ea = centre_a.expand(*shape, 2), heading_a.expand(shape), half_a.expand(*shape, 2)
    cb, hb, eb = centre_b.expand(*shape, 2), heading_b.expand(shape), half_b.expand(*shape, 2)
    gaps = sat_gaps(ca, ha, ea, cb, hb, eb)
    depth = gaps.amax(dim=-1)
    corners_a = box_corners(ca, ha, ea)
    corners_b = box_corners(cb, hb, eb)
    d_ab = _points_to_box_distance(corners_a, cb, hb, eb).amin(dim=-1)
    d_ba = _points_to_box_distance(corners_b, ca, ha, ea).amin(dim=-1)
    separated = torch.minimum(d_ab, d_ba)
    return torch.where(depth < 0.0, depth, separated)


def pairwise_signed_distance(centre: torch.Tensor, heading: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """Signed distance between every pair of N boxes: (..., N, 2) -> (..., N, N).

    The diagonal holds +inf, so that minima over partners ignore self-pairs.
    """
    n = heading.shape[-1]
    sd = signed_distance(
        centre[..., :, None, :],
        heading[..., :, None],
        half[..., :, None, :],
        centre[..., None, :, :],
        heading[..., None, :],
        half[..., None, :, :],
    )
    eye = torch.eye(n, dtype=torch.bool, device=centre.device)
    return sd.masked_fill(eye, math.inf)


def ray_box_distance(
    origin: torch.Tensor,
    ray_cos: torch.Tensor,
    ray_sin: torch.Tensor,
    centre: torch.Tensor,
    heading: torch.Tensor,
    half: torch.Tensor,
) -> torch.Tensor:
    """Distance along rays to the first hit with boxes (slab method), +inf where missed.

    Args:
        origin: (..., 2) ray origins, broadcast against the boxes.
        ray_cos, ray_sin: (..., R) ray directions; the box dimensions sit before R.
        centre, heading, half: the boxes, shapes (..., 2), (...), (..., 2).

    Returns:
        (..., R) hit distances in m. A ray whose origin lies inside a box does not hit it.
    """
    c, s = torch.cos(heading), torch.sin(heading)
    px = origin[..., 0] - centre[..., 0]
    py = origin[..., 1] - centre[..., 1]
    ox = (c * px + s * py)[..., None]  # origin in the box frame, (..., 1)
    oy = (-s * px + c * py)[..., None]
    dx = ray_cos * c[..., None] + ray_sin * s[..., None]  # direction in the box frame, (..., R)
    dy = ray_sin * c[..., None] - ray_cos * s[..., None]
    hx, hy = half[..., 0, None], half[..., 1, None]
    # A direction exactly parallel to a slab would give 0 * inf; nudge it off zero.
    tiny = torch.finfo(dx.dtype).tiny
    inv_x = 1.0 / torch.where(dx == 0.0, tiny, dx)
    inv_y = 1.0 / torch.where(dy == 0.0, tiny, dy)
    mid_x, rad_x = -ox * inv_x, hx * inv_x.abs()
    mid_y, rad_y = -oy * inv_y, hy * inv_y.abs()
    t_enter = torch.maximum(mid_x - rad_x, mid_y - rad_y)
    t_exit = torch.minimum(mid_x + rad_x, mid_y + rad_y)
    hit = (t_enter <= t_exit) & (t_enter > 0.0)
    return torch.where(hit, t_enter, math.inf)


def lateral_offset(pos_m: torch.Tensor, origin_m: torch.Tensor, unit: torch.Tensor) -> torch.Tensor:
    """Signed offset of ``pos_m`` from the line through ``origin_m`` along ``unit`` (positive to its
    left), all (..., 2)."""
    rel = pos_m - origin_m
    return unit[..., 0] * rel[..., 1] - unit[..., 1] * rel[..., 0]
