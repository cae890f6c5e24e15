"""SAT overlap and signed distance: golden values, and agreement with FCL on random boxes."""

import math

import pytest
import torch
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from sim import fcl_check
from sim.geometry import boxes_overlap, pairwise_signed_distance, ray_box_distance, signed_distance, wrap_angle

D = torch.float64


def t(*v):
    return torch.tensor(v, dtype=D)


def sd(a, b):
    return float(signed_distance(t(*a[:2]), t(a[2]), t(*a[3:]), t(*b[:2]), t(b[2]), t(*b[3:])))


def test_golden_distances():
    # Two unit squares (half 0.5) side by side, centres 3 m apart: gap 3 - 0.5 - 0.5 = 2.
    assert sd((0, 0, 0, 0.5, 0.5), (3, 0, 0, 0.5, 0.5)) == pytest.approx(2.0)
    # Diagonal offset (3, 3): corner to corner, sqrt(2^2 + 2^2) = 2.828427.
    assert sd((0, 0, 0, 0.5, 0.5), (3, 3, 0, 0.5, 0.5)) == pytest.approx(math.sqrt(8.0))
    # Overlap by 0.25 along x (centres 0.75 apart): depth 0.25.
    assert sd((0, 0, 0, 0.5, 0.5), (0.75, 0, 0, 0.5, 0.5)) == pytest.approx(-0.25)
    # A square rotated 45 deg (corner reach 0.5 sqrt 2 = 0.7071) 2 m to the right of a unit
    # square: gap 2 - 0.5 - 0.7071 = 0.7929.
    assert sd((0, 0, 0, 0.5, 0.5), (2, 0, math.pi / 4, 0.5, 0.5)) == pytest.approx(2 - 0.5 - math.sqrt(0.5))


def test_pairwise_diagonal_is_inf_and_symmetric():
    c = torch.tensor([[0.0, 0.0], [3.0, 1.0], [-2.0, 4.0]], dtype=D)
    h = torch.tensor([0.1, 1.0, -0.7], dtype=D)
    e = torch.tensor([[2.35, 0.95], [0.35, 0.3], [0.35, 0.3]], dtype=D)
    m = pairwise_signed_distance(c, h, e)
    assert torch.isinf(m.diagonal()).all()
    off = ~torch.eye(3, dtype=torch.bool)
    assert torch.allclose(m[off], m.T[off])


def test_wrap_angle():
    assert float(wrap_angle(torch.tensor(3 * math.pi / 2))) == pytest.approx(-math.pi / 2)
    assert float(wrap_angle(torch.tensor(-math.pi))) == pytest.approx(-math.pi)


def test_ray_box_golden():
    # From the origin along +x to a box at x = 10 with half length 2: hit at 8.
    d = ray_box_distance(t(0, 0), t(1.0)[None], t(0.0)[None], t(10, 0), t(0.0), t(2, 1))
    assert float(d[0]) == pytest.approx(8.0)
    # Along +y the same box is missed.
    d = ray_box_distance(t(0, 0), t(0.0)[None], t(1.0)[None], t(10, 0), t(0.0), t(2, 1))
    assert math.isinf(float(d[0]))
    # Box rotated 90 deg: its half width 1 faces the ray, hit at 9.
    d = ray_box_distance(t(0, 0), t(1.0)[None], t(0.0)[None], t(10, 0), t(math.pi / 2), t(2, 1))
    assert float(d[0]) == pytest.approx(9.0)


coord = st.floats(-6.0, 6.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
half = st.floats(0.1, 3.0, allow_nan=False)
box = st.tuples(coord, coord, angle, half, half)


@settings(max_examples=2500)
@given(a=box, b=box)
@example(a=(0.0, 0.0, 0.0, 2.35, 0.95), b=(2.7, 0.0, 0.0, 0.35, 0.3))
def test_overlap_agrees_with_fcl(a, b):
    ours_sd = sd(a, b)
    # Pairs within 1e-6 m of touching are exempt (either answer is right to rounding).
    assume(abs(ours_sd) > 1e-6)
    ours = bool(boxes_overlap(t(*a[:2]), t(a[2]), t(*a[3:]), t(*b[:2]), t(b[2]), t(*b[3:])))
    theirs = fcl_check.overlap(a[:3], a[3:], b[:3], b[3:])
    assert ours == theirs
    assert ours == (ours_sd < 0)
    if not ours:
        assert ours_sd == pytest.approx(fcl_check.distance(a[:3], a[3:], b[:3], b[3:]), abs=1e-5)


def test_vectorised_overlap_agrees_with_fcl_on_5000_seeded_pairs():
    # The batched path (all pairs at once), against FCL one pair at a time.
    g = torch.Generator().manual_seed(7)
    n = 5000
    ca = (torch.rand(n, 2, generator=g, dtype=D) - 0.5) * 12
    cb = (torch.rand(n, 2, generator=g, dtype=D) - 0.5) * 12
    ha = (torch.rand(n, generator=g, dtype=D) - 0.5) * 2 * math.pi
    hb = (torch.rand(n, generator=g, dtype=D) - 0.5) * 2 * math.pi
    ea = 0.1 + 2.9 * torch.rand(n, 2, generator=g, dtype=D)
    eb = 0.1 + 2.9 * torch.rand(n, 2, generator=g, dtype=D)
    ours = boxes_overlap(ca, ha, ea, cb, hb, eb).numpy()
    dist = signed_distance(ca, ha, ea, cb, hb, eb).numpy()
    compared, disagree, worst = 0, 0, 0.0
    for k in range(n):
        if abs(dist[k]) <= 1e-6:
            continue
        pa, pb = (*ca[k].tolist(), float(ha[k])), (*cb[k].tolist(), float(hb[k]))
        theirs = fcl_check.overlap(pa, ea[k].tolist(), pb, eb[k].tolist())
        compared += 1
        disagree += int(theirs != bool(ours[k]))
        if not theirs:
            worst = max(worst, abs(dist[k] - fcl_check.distance(pa, ea[k].tolist(), pb, eb[k].tolist())))
    assert compared >= 2000
    assert disagree == 0
    assert worst < 1e-5
    assert 0.1 < ours.mean() < 0.9  # both outcomes are well represented
