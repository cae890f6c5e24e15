"""Episode rendering: what a GIF draws of a highlighted pair, frame by frame."""

import numpy as np
from PIL import Image

from sim.map import arterial_map
from sim.render import render_episode
from sim.state import ACTIVE, FINISHED

DT_S = 0.1


def _magenta_pixels(frame: Image.Image) -> int:
    rgb = np.asarray(frame.convert("RGB")).astype(int)
    return int(((rgb[..., 0] > 150) & (rgb[..., 1] < 90) & (rgb[..., 2] > 150)).sum())


def _trace(steps: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A vehicle driving east along y = -5 m at 8 m/s and a robot walking north along x = 10 m at 1.5 m/s;
    the robot has finished (no longer drawn) from step 30."""
    t = np.arange(steps) * DT_S
    poses = np.zeros((steps, 2, 3))
    poses[:, 0] = np.stack([-20.0 + 8.0 * t, np.full(steps, -5.0), np.zeros(steps)], axis=1)
    poses[:, 1] = np.stack([np.full(steps, 10.0), -8.0 + 1.5 * t, np.full(steps, np.pi / 2)], axis=1)
    status = np.full((steps, 2), ACTIVE)
    status[30:, 1] = FINISHED
    return poses, status


def test_gif_trails_the_highlighted_pair_and_draws_every_frame(tmp_path):
    poses, status = _trace()
    half = np.array([[2.3, 1.0], [0.4, 0.35]])
    kinds = np.array([True, False])
    marked = render_episode(
        arterial_map(), poses, status, kinds, half, tmp_path / "m.gif", DT_S, highlight=(0, 1), labels=("3", "7")
    )
    plain = render_episode(arterial_map(), poses, status, kinds, half, tmp_path / "p.gif", DT_S)
    with Image.open(marked) as gif, Image.open(plain) as ref:
        assert gif.n_frames == ref.n_frames == 20  # every second step of 40
        counts = []
        for i in range(gif.n_frames):
            gif.seek(i)
            ref.seek(i)
            counts.append(_magenta_pixels(gif))
            assert _magenta_pixels(ref) == 0  # nothing is marked without a highlight
    # The outlines show from the first frame; the trails grow over the first 2 s, after which each agent's
    # trail keeps its length, and the robot's outline and trail go once it has finished.
    assert counts[0] > 0
    assert counts[10] > counts[1] > counts[0]
    assert counts[-1] < counts[14]


def _pixels_of(image: Image.Image, rgb: tuple[int, int, int]) -> int:
    a = np.asarray(image.convert("RGB")).astype(int)
    return int((np.abs(a - np.array(rgb)).max(axis=-1) <= 3).sum())


def test_png_names_the_pair_without_hiding_either_agent(tmp_path):
    poses, status = _trace()
    half = np.array([[2.3, 1.0], [0.4, 0.35]])
    kinds = np.array([True, False])
    args = (arterial_map(), poses, status, kinds, half)
    opts = dict(highlight=(0, 1), png_step=20, focus_m=12.0)
    named = render_episode(*args, tmp_path / "n.png", DT_S, labels=("3", "7"), **opts)
    bare = render_episode(*args, tmp_path / "b.png", DT_S, **opts)
    with Image.open(named) as a, Image.open(bare) as b:
        assert _magenta_pixels(a) > _magenta_pixels(b)  # the names are written
        for fill in [(31, 119, 180), (255, 127, 14)]:  # tab:blue (the vehicle) and tab:orange (the robot)
            assert _pixels_of(b, fill) > 50
            assert _pixels_of(a, fill) == _pixels_of(b, fill)
