"""The exact checker: tunnelling between steps, and trajectory confirmation."""

import math

import numpy as np
import torch

from sim import fcl_check
from sim.dynamics import vehicle_step

CAR = (2.35, 0.95)
ROBOT = (0.35, 0.3)


def _hard_left_step():
    # A vehicle at 13.89 m/s with full left steering (0.6 rad) for one 0.1 s step.
    d = torch.float64
    pos, hd, _ = vehicle_step(
        torch.zeros(2, dtype=d),
        torch.tensor(0.0, dtype=d),
        torch.tensor(13.89, dtype=d),
        torch.tensor(0.0, dtype=d),
        torch.tensor(0.6, dtype=d),
        2.9,
        13.89,
        0.1,
    )
    return (0.0, 0.0, 0.0), (float(pos[0]), float(pos[1]), float(hd))


def test_tunnelling_caught_by_continuous_missed_by_discrete():
    a0, a1 = _hard_left_step()
    # A robot 6 cm ahead of the bumper, offset to the right: the car's front sweeps through it
    # while turning, but it is clear of the car at both poses (found by a grid search over
    # robot positions; about 0.47 m deep at mid-step).
    robot = (2.76, -0.33, 0.0)
    assert a1[0] > 1.2  # it moved about 1.23 m along x and turned by about 0.31 rad
    assert not fcl_check.overlap(a0, CAR, robot, ROBOT)
    assert not fcl_check.overlap(a1, CAR, robot, ROBOT)
    swept = fcl_check.swept_collision(a0, a1, CAR, robot, robot, ROBOT)
    assert swept.collide and swept.fcl_ccd and swept.sampled
    assert 0.0 < swept.time_of_contact < 1.0

    poses = np.array([[a0, robot], [a1, robot]])
    active = np.ones((2, 2), dtype=bool)
    half = np.array([CAR, ROBOT])
    assert fcl_check.check_trajectory(poses, active, half, swept=False) == []
    found = fcl_check.check_trajectory(poses, active, half, swept=True)
    assert [(c.kind, c.i, c.j, c.step) for c in found] == [("swept", 0, 1, 0)]


def test_translation_time_of_contact_golden():
    # Car moving sideways from y = -3 to y = 3 past a robot at the origin: contact when the
    # car's top edge (y + 0.95) meets the robot's bottom (-0.3): y = -1.25, at (3 - 1.25) / 6.
    r = fcl_check.swept_collision((0, -3, 0), (0, 3, 0), CAR, (0, 0, 0), (0, 0, 0), ROBOT)
    assert r.collide
    assert abs(r.time_of_contact - 1.75 / 6.0) < 0.02


def test_no_false_contact_for_parallel_passing():
    # Two cars in adjacent lanes (3.5 m apart) passing each other: never in contact.
    r = fcl_check.swept_collision((-5, -1.75, 0), (5, -1.75, 0), CAR, (5, 1.75, math.pi), (-5, 1.75, math.pi), CAR)
    assert not r.collide


def test_discrete_contacts_reported_per_step():
    poses = np.array([[(0, 0, 0), (10, 0, 0)], [(0, 0, 0), (3, 0, 0)], [(0, 0, 0), (2, 0, 0)]], dtype=float)
    active = np.array([[1, 1], [1, 1], [1, 0]], dtype=bool)
    half = np.array([CAR, ROBOT])
    found = fcl_check.check_trajectory(poses, active, half)
    # Step 1: the robot's rear (3 - 0.35 = 2.65) is clear of the bumper (2.35) -> swept check
    # between steps 0 and 1 finds nothing; step 2 the robot is inactive.
    assert found == []
    poses[1, 1] = (2.5, 0, 0)  # now 2.5 - 0.35 = 2.15 < 2.35: overlap
    found = fcl_check.check_trajectory(poses, active, half)
    assert [(c.kind, c.step) for c in found] == [("discrete", 1)]


def test_simulator_collisions_are_confirmed_by_fcl():
    from dmps_verify.simulate import make_controller, run_episodes
    from sim.config import SimConfig
    from sim.scenario import generate

    cfg = SimConfig(lidar_beams=0)
    result = run_episodes([generate("dense", 0)], make_controller("scripted", cfg), cfg, record=[0])
    trace = result.traces[0]
    collided = set(np.nonzero(trace.status[-1] == 3)[0].tolist())
    assert collided  # this episode has collisions (8 agents, 4 pairs)
    contacts = fcl_check.check_trajectory(trace.poses, trace.on_map(), trace.half, swept=False)
    confirmed = {c.i for c in contacts} | {c.j for c in contacts}
    assert confirmed == collided
