"""Constants and configuration of the simulator, with units (DESIGN.md sections 3 to 5)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields


def _check_positive(obj, *names: str) -> None:
    for name in names:
        if not getattr(obj, name) > 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be > 0, got {getattr(obj, name)}")


@dataclass(frozen=True)
class VehicleParams:
    """A sedan with kinematic bicycle dynamics."""

    length_m: float = 4.7
    width_m: float = 1.9
    wheelbase_m: float = 2.9
    accel_min_mps2: float = -8.0
    accel_max_mps2: float = 4.0
    steer_max_rad: float = 0.6
    """Steering angle bound; the action is the angle, in [-steer_max, steer_max]."""
    speed_max_mps: float = 13.89
    """50 km/h."""

    def __post_init__(self) -> None:
        _check_positive(self, "length_m", "width_m", "wheelbase_m", "steer_max_rad", "speed_max_mps")
        if not self.accel_min_mps2 < 0 < self.accel_max_mps2:
            raise ValueError("VehicleParams.accel_min_mps2 must be < 0 < accel_max_mps2")


@dataclass(frozen=True)
class RobotParams:
    """A delivery robot moving along a fixed corridor."""

    length_m: float = 0.7
    width_m: float = 0.6
    accel_min_mps2: float = -1.0
    accel_max_mps2: float = 1.0
    speed_max_mps: float = 1.389
    """5 km/h."""

    def __post_init__(self) -> None:
        _check_positive(self, "length_m", "width_m", "speed_max_mps")
        if not self.accel_min_mps2 < 0 < self.accel_max_mps2:
            raise ValueError("RobotParams.accel_min_mps2 must be < 0 < accel_max_mps2")


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the reward terms of DESIGN.md section 4 (paper Eq. 6); the values are ours."""

    goal: float = 10.0
    """Sparse reward on reaching the goal."""
    progress: float = 5.0
    """Dense part of r_goal: this weight times the fraction of the route covered in the step.

    It is potential-based shaping (Ng et al., 1999) with potential ``progress * s / L``, so it does
    not change which policies are optimal; it tells an agent early that driving on pays. Without it
    the policies we trained learned to stop near the entries (docs/RESULTS.md)."""
    lane_keeping: float = 1.0
    """Vehicles only, also potential-based shaping: potential ``-lane_keeping * |d| / lane width``
    with d the lateral offset from the centre line of the entry lane, so a step towards the centre
    earns what a step away from it costs. Without it trained vehicles drifted into the opposing
    lanes and stopped nose to nose in the middle of the intersection (docs/RESULTS.md)."""
    time_per_step: float = 0.01
    """Penalty per active step."""
    comfort: float = 0.05
    """Penalty weight on squared normalised jerk, ((a_t - a_{t-1}) / accel range)^2."""
    proximity: float = 0.2
    """Scale of the dense separation penalty."""
    proximity_vr: float = 2.0
    """Pair-type weight, vehicle-robot (asymmetric vulnerability: weighs most)."""
    proximity_vv: float = 1.0
    proximity_rr: float = 1.0
    """Robot-robot weight. At 0.5 with a 1 m safe distance the penalty started too late for a
    robot at 1.39 m/s (about 1 m to stop): trained robots crossed the corridor intersections
    without yielding (robot-robot collisions were 17-21% of agents, docs/RESULTS.md)."""
    safe_distance_vr_m: float = 3.0
    """Separation under which the vehicle-robot proximity penalty starts, m."""
    safe_distance_vv_m: float = 2.0
    safe_distance_rr_m: float = 2.0
    collision: float = 10.0
    """Penalty when the agent collides (it then ends)."""
    offroad: float = 5.0
    """Penalty when a vehicle leaves the road (it then ends)."""
    timeout: float = 0.0
    """Penalty to each agent still on its way when the episode limit ends it. 0 by default: a timed-out
    agent then only misses the goal reward. Pair it with ``SimConfig.clock_feature``: an agent without a
    clock cannot see the limit coming."""

    def __post_init__(self) -> None:
        _check_positive(self, "safe_distance_vr_m", "safe_distance_vv_m", "safe_distance_rr_m")
        for f in fields(self):
            if getattr(self, f.name) < 0:
                raise ValueError(f"RewardConfig.{f.name} must be >= 0 (weights are magnitudes)")


@dataclass(frozen=True)
class EnergyConfig:
    """Longitudinal vehicle model for traction energy (DESIGN.md section 5)."""

    mass_kg: float = 1500.0
    rolling_resistance: float = 0.010
    """Rolling-resistance coefficient C_rr."""
    drag_area_m2: float = 0.64
    """C_d * A."""
    air_density_kgpm3: float = 1.2
    drivetrain_efficiency: float = 0.90
    """Battery-to-wheel efficiency for traction."""
    regen_efficiency: float = 0.60
    """Fraction of the braking power at the wheel recovered to the battery."""
    gravity_mps2: float = 9.81

    def __post_init__(self) -> None:
        _check_positive(self, "mass_kg", "drivetrain_efficiency", "gravity_mps2")
        if not 0.0 <= self.regen_efficiency <= 1.0:
            raise ValueError("EnergyConfig.regen_efficiency must be in [0, 1]")


@dataclass(frozen=True)
class SimConfig:
    """Everything the simulator needs besides the scenarios."""

    dt_s: float = 0.1
    """Control period, s."""
    episode_limit_s: float = 45.0
    lidar_beams: int = 32
    """Number of LiDAR beams over 360 degrees; 0 disables the LiDAR."""
    lidar_range_m: float = 30.0
    k_nearest: int = 6
    """Length of the object list of nearest agents in the observation."""
    object_range_m: float = 30.0
    """Agents farther than this are left out of the object list, m."""
    object_ranking: str = "distance"
    """How the object list picks its ``k_nearest`` agents among those within range: ``distance``
    (centre distance now) or ``approach`` (the closest centre distance over the next
    ``sim.sensors.APPROACH_HORIZON_S`` under constant velocities, so an agent that closes in fast
    from afar is listed before one that is near but moving away)."""
    safety_cost: str = "separation"
    """The ground-truth safety cost the step reports (``sim.safety``): ``separation`` or
    ``closing`` (each pair weighed by how fast the agent moves towards the other)."""
    encounter_features: bool = True
    """Append the encounter features of ``sim.spaces.ENCOUNTER_FEATURES`` to each object of the list
    (near-field closeness, time to and clearance at the closest approach under constant velocity).
    Off, the object list is the 9 raw features of the first checkpoints (docs/RESULTS.md)."""
    crossing_features: bool = False
    """Append the crossing features of ``sim.spaces.CROSSING_FEATURES`` to each object of the list: where
    the two agents' heading lines cross ahead of both, and which of them gets there first at its present
    speed. The encounter features are the same for both agents of a pair, so two agents of one shared
    policy that meet symmetrically have no cue for which should yield. Off: every shipped checkpoint."""
    clock_feature: bool = False
    """Append the time left in the episode, (limit - t) / limit in [0, 1], as the last entry of every
    agent's observation (``sim.spaces.CLOCK_FEATURE``). Off, an agent cannot tell how close the limit
    is (every shipped checkpoint; docs/RESULTS.md, sixteenth session)."""
    chunk_size: int = 64
    """The step processes the batch in chunks of this many scenarios (memory traffic)."""
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    robot: RobotParams = field(default_factory=RobotParams)
    reward: RewardConfig = field(default_factory=RewardConfig)
    energy: EnergyConfig = field(default_factory=EnergyConfig)

    def __post_init__(self) -> None:
        _check_positive(self, "dt_s", "episode_limit_s", "lidar_range_m", "object_range_m", "chunk_size")
        if self.object_ranking not in ("distance", "approach"):
            raise ValueError(f"SimConfig.object_ranking must be 'distance' or 'approach', not {self.object_ranking!r}")
        if self.lidar_beams < 0:
            raise ValueError("SimConfig.lidar_beams must be >= 0")
        if self.k_nearest < 0:
            raise ValueError("SimConfig.k_nearest must be >= 0")
        if self.safety_cost not in ("separation", "closing"):
            raise ValueError(f"SimConfig.safety_cost must be 'separation' or 'closing', got {self.safety_cost!r}")

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_limit_s / self.dt_s))
