"""MAPPO training of every variant on the vectorised simulator, with checkpoints and resume.

One iteration: a rollout of ``rollout_len`` steps in ``num_envs`` scenarios (finished scenarios
restart with the next generated one), GAE on de-normalised values, then ``epochs`` passes of
clipped PPO over ``minibatches`` minibatches per class, and (DMPS variants) an update of the
latent model and critic on the same rollout.

DMPS feedback to the actor (the documented loss term): for the DMPS variants the actor loss
gets ``safety_coef * mean relu(C(o, mu(o)) - safety_tolerance)``, the learned trajectory cost of the
policy's mean action above a tolerance (0 by default, so the plain mean C), with the model frozen for
that term. Its gradient is DMPS's own dC/da pushed through the actor, so the policy learns to propose
actions that need less correction.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import nn

from controllers.action_mask import (
    ROBOT_BRAKE_INDEX,
    VEHICLE_BRAKE_INDEX,
    action_mask,
    robot_actions,
    vehicle_actions,
)
from controllers.dmps import DMPSConfig, DMPSModel, correct, dmps_losses, held_action_loss
from controllers.policy import CategoricalActor, Critic, GaussianActor, ValueNorm
from controllers.variants import VARIANTS, VariantSpec, sim_config_for, variant_spec
from dmps_verify import checkpoint
from sim.config import RobotParams, SimConfig, VehicleParams
from sim.env import IntersectionEnv
from sim.geometry import box_corners
from sim.map import ROAD_EDGE_Y_M
from sim.scenario import DENSITIES, generate
from sim.spaces import PROPRIO_FEATURES, denormalize_action, normalize_action, slot_speed_max
from sim.state import COLLIDED, FINISHED, ScenarioBatch, SimState

N_PROPRIO = len(PROPRIO_FEATURES)


@dataclass(frozen=True)
class TrainArgs:
    """Settings of one training run (CleanRL style: one docstring per field)."""

    variant: str = "dmps"
    """One of vanilla, rs, am, dmps, dmps-no-pred, dmps-no-grad."""
    steps: int = 50_000_000
    """Budget in agent-steps: slots x scenarios x simulated steps."""
    seed: int = 0
    out: str = "runs/train"
    num_envs: int = 64
    rollout_len: int = 64
    density: str = "dense"
    curriculum: str = "light:0.4"
    """Lighter traffic first: ``"light:0.3,medium:0.2"`` draws light scenarios for the first 30% of
    the step budget, medium ones for the next 20%, then ``density``'s (the slots stay ``density``'s,
    the lighter scenarios leave some empty). Empty: ``density`` throughout. Trained in dense traffic
    from the start, DMPS-MAPPO's vehicles learnt to wait before the robot corridors for the whole
    episode; after 40% of the budget in light traffic they cross (docs/RESULTS.md)."""
    curriculum_mix: float = 0.0
    """After the curriculum's lighter stages, this share of the scenarios is still drawn from its first
    stage's density (each scenario's draw fixed by its index, so a resumed run draws the same). Easier
    scenes kept in the mix are a guard against forgetting: at the switch to dense traffic one class's
    training success can fall to 0 and stay there (docs/RESULTS.md, twenty-second session). Tried at
    0.25 on a seed whose vehicles froze, it did not stop the freeze (twenty-third session). 0: the
    final stage's density only (the shipped models)."""
    freeze_floor: float = 0.0
    """Freeze guard, in percent of a class's agents: after the curriculum's lighter stages, when the
    training success of the vehicles or of the robots, averaged over the last ``freeze_window``
    iterations, falls below this, new scenarios are drawn from the curriculum's first density again
    until that class is back at ``freeze_recover``; then the final density returns. At the switch to
    dense traffic one class can learn to stand at its start for the whole episode and stay there (2 of
    6 seeds with 64 scenes, docs/RESULTS.md); the lighter traffic is where it had learnt to move. The
    state is saved with the checkpoint. Tried at 10 on the two frozen seeds it did not cure the freeze: the
    class moved again in light scenes and stood again each time the dense ones came back (twenty-fourth
    session). 0: off (the shipped models)."""
    freeze_recover: float = 50.0
    """The class's training success, percent, averaged over ``freeze_window`` iterations, that ends a
    ``freeze_floor`` fallback."""
    freeze_window: int = 4
    """Iterations the freeze guard averages a class's training success over."""
    lr: float = 3e-4
    lr_final: float | None = None
    """The actors' and critics' learning rate at the end of the budget, reached linearly from ``lr``
    (the linear decay of the MAPPO reference code, there to 0); None: ``lr`` throughout. It follows
    the agent-steps done, so a resumed run continues the same schedule. The DMPS model's rate
    (``dmps_lr``) stays constant: its critic has to keep up with the policy."""
    average_from: float | None = None
    """Stochastic weight averaging: from this fraction of the budget on, the weights ``final`` ships are
    the running mean of the agents' weights after each iteration (every network, the DMPS model
    included), while training goes on from the raw weights. The raw last weights are saved beside it as
    ``last``. None: ``final`` holds the last weights (the shipped models)."""
    epochs: int = 5
    minibatches: int = 4
    gamma: float = 0.99
    robot_gamma: float | None = None
    """The robots' discount (None: ``gamma``). A robot's route takes 160-220 steps against a vehicle's 86,
    so at 0.99 a robot at its start sees its goal at a fifth of its worth; the shipped robots averaged 0.77-0.89
    m/s of their 1.39 and 15-30% of them timed out (docs/RESULTS.md, fifteenth session)."""
    gae_lambda: float = 0.95
    clip: float = 0.2
    ent_coef: float = 0.003
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 128
    log_std_init: float = -1.2
    """Initial log standard deviation of the vehicles' acceleration, normalised units."""
    robot_log_std_init: float = -0.5
    """Initial log std of the robots' acceleration. Per-step noise on an acceleration averages out
    in the speed: at -1.2 (0.3 m/s^2) a robot never tried slowing down enough to let another pass,
    and trained robots ignored crossing conflicts (docs/RESULTS.md)."""
    steer_log_std_init: float = -2.0
    """Initial log std of the vehicles' steering. Steering noise is integrated twice (heading, then
    position), so at speed a wide steering distribution drives vehicles off the road and teaches
    them to crawl; it starts narrower than the acceleration's."""
    bound_coef: float = 0.1
    """Weight of the penalty on Gaussian means outside [-1, 1], ``relu(|mu| - 1)^2``. Samples are
    clipped to the bounds, so a mean far outside them stops exploring (every sample executes the
    same bound); the penalty keeps the means near the box."""
    effective_bound_coef: float = 0.0
    """Weight of the penalty on acceleration means beyond what the dynamics can do at the agent's speed,
    ``relu(lo - mu)^2 + relu(mu - hi)^2`` with ``[lo, hi]`` the normalised ``[-v / dt, (v_max - v) / dt]``
    (``effective_accel_bounds``). The same reason as ``bound_coef``, one step finer: at standstill every
    braking command executes as zero, at top speed every positive one, so a mean there explores only on
    one side of the edge. A vehicle policy whose mean sat below the edge at standstill sampled a start in
    under 1% of its steps and stayed stopped (docs/RESULTS.md, fifteenth session). 0: the shipped models."""
    robot_effective_bound_coef: float | None = None
    """The robots' ``effective_bound_coef`` (None: the same). With the term on both classes the shipped
    settings' robots stopped yielding at the corridor crossings (robot-robot collisions 1.8 -> 8.0%, seed
    0, docs/RESULTS.md, fifteenth session): a braking mean at standstill keeps a waiting robot still even
    when the mean moves a little, one at the edge does not."""
    discrete_init: str = "gaussian"
    """AM-MAPPO's initial action distribution: ``gaussian`` (the continuous actors' initial Gaussians,
    coasting at 0 m/s^2 with ``log_std_init`` / ``steer_log_std_init`` / ``robot_log_std_init``,
    evaluated on the discrete set and normalised) or ``uniform`` (equal logits, as before the
    option existed: the mean vehicle command is then a 1.6 m/s^2 brake and two thirds of the
    commands steer). Only the initialisation; loading a checkpoint is unaffected."""
    lidar_beams: int = 32
    encounter_features: bool = True
    """``SimConfig.encounter_features``: closeness and closest-approach features per listed object.
    Checkpoints written before it existed load with it off."""
    object_ranking: str = "approach"
    """``SimConfig.object_ranking``: which agents the object list holds (``distance``: the nearest now;
    ``approach``: the nearest over the next 3 s at constant velocities, which halved DMPS-MAPPO's
    collisions on seed 0, docs/RESULTS.md). Checkpoints written before it existed load with
    ``distance``."""
    crossing: bool = False
    """``SimConfig.crossing_features``: where each listed agent's heading line crosses the ego's, and who
    gets there first (a cue for which of two agents of one shared policy yields)."""
    clock: bool = False
    """``SimConfig.clock_feature``: the time left in the episode as the observation's last entry."""
    timeout_penalty: float = 0.0
    """``RewardConfig.timeout``: the penalty to an agent the episode limit ends on its way."""
    dmps_latent: int = 64
    """Latent size of the shipped DMPS model (the paper's 256 is ``--dmps-latent 256``)."""
    dmps_hidden: int = 64
    dmps_horizon: int | None = None
    """DMPS horizon H of ``dmps`` and ``dmps-no-grad`` (None: the variant's, 10, the paper's). At dt 0.1 s,
    H = 10 looks 1 s ahead, less than a robot needs to stop from top speed (1.4 s) or a vehicle (1.7 s).
    ``dmps-no-pred`` keeps H = 1: that is its ablation. Checkpoints written before it existed load with None."""
    dmps_alpha: float = 0.3
    dmps_lr: float = 1e-3
    safety_coef: float = 0.5
    """Weight of the actor's predicted-cost term (DMPS variants), for robots, and for vehicles too
    unless ``vehicle_safety_coef`` is set."""
    vehicle_safety_coef: float | None = None
    """Weight of the predicted-cost term for vehicles (None: ``safety_coef``)."""
    safety_tolerance: float = 0.0
    """The actor's predicted-cost term penalises only the part of C above this, ``relu(C - tol)`` per
    sample (0: all of it, C >= 0). A frozen agent's C is far below a moving one's (docs/RESULTS.md),
    so a tolerance leaves low-risk states to the reward and keeps the push where a collision looms."""
    robot_safety_horizon: int | None = None
    """Steps the robots' predicted-cost term max-pools over (None: the model's H). The correction
    still looks the model's H ahead; only the actor's training signal is shortened (an experiment:
    at H = 20 the full-horizon term made robots stop at their corridor entries, docs/RESULTS.md)."""
    team_progress: float = 0.0
    """Each agent's training reward also gets this times the mean progress term of the agents that
    acted in its scene (``team_credit``), so a robot that leaves a vehicle a gap shares its
    progress. 0: off (the shipped models). Uncentred it adds about 0.02 per step in dense traffic at 1.0, twice
    the time penalty, so some seeds' vehicles learn to stand (docs/RESULTS.md, eighteenth session)."""
    robot_team_progress: float | None = None
    """The robots' ``team_progress`` (None: the same). With ``team_progress=0`` only the robots share the
    scene's progress and a vehicle's reward stays its own (tried: more vehicle-robot collisions, docs/RESULTS.md)."""
    team_progress_centred: bool = False
    """Centre the team credit over the batch's scenes at each step (``team_credit``), so that it does not
    offset the time penalty."""
    team_progress_moving: bool = False
    """Only agents that make progress in the step get the team credit (``team_credit``)."""
    team_progress_from: float = 0.0
    """Share of the budget after which ``team_progress`` applies (0: from the start). (Tried at 0.4, the start
    of the dense phase of ``curriculum=light:0.4``: the training success collapsed at the switch.)"""
    safety_samples: int = 1024
    """Samples of each minibatch the predicted-cost term is evaluated on."""
    dmps_columns: int = 384
    """Agent sequences per iteration the latent model and critic are trained on."""
    dmps_passes: int = 1
    """Gradient steps of the latent model and critic per iteration."""
    held_samples: int = 512
    """Agent states per iteration whose held-action costs are simulated (DMPS variants; 0: off)."""
    held_buffer: int = 0
    """Held-action states kept across iterations, a first-in first-out replay the critic is fitted
    on (0: only this iteration's ``held_samples``). A target is the simulator's cost along recorded
    traffic, a fact about that state whatever the policy is now, so old ones stay valid. With 512
    fresh states and one gradient step per iteration the shipped critic saw each state once, and
    fitted on held-out states it followed the true action differences with correlation 0.3-0.6
    (docs/RESULTS.md, twelfth session)."""
    held_batch: int = 1024
    """States drawn from the replay for each gradient step of the critic (with ``held_buffer``)."""
    held_actions: int = 4
    """Held actions per sampled state: the executed one and random ones, uniform on the box."""
    held_steering: str = "random"
    """Steering of the random held actions: ``random`` (uniform on the box, like the acceleration) or
    ``executed`` (the executed one, so only the acceleration varies between a state's held actions).
    A steering angle held for H = 20 steps at speed leaves the lane, and a critic that learnt this
    well enough steered the correction off the road (docs/RESULTS.md, thirteenth session)."""
    dmps_cost_scale: float = 1.0
    """The critic learns this multiple of the simulator's safety cost (a larger scale moves its
    softplus output off the flat part near zero, where dC/da is damped)."""
    held_cost: str = "closing"
    """The DMPS critic's ground truth: ``closing`` (``sim.safety``'s closing-weighted cost, for the
    held-action targets and the rollout targets alike), ``all`` (the plain separation cost; with
    it the actor's predicted-cost term pushed agents away from their followers: docs/RESULTS.md)
    or ``ahead`` (held-action targets count only agents whose centre is in front: an experiment)."""
    road_cost: float = 0.0
    """Weight of a road-edge term in the DMPS critic's ground truth, held-action and rollout targets
    alike (``road_edge_cost``; 0: off, the shipped models). The simulator's safety cost counts
    only other agents, so a critic trained on it learns that steering away from them is safe even
    off the road: with the held-action replay the correction steered 28% of the vehicles off
    (docs/RESULTS.md, thirteenth session). The reference controllers bound the road edge too."""
    road_margin_m: float = 0.5
    """Gap between a vehicle's outermost corner and the road edge under which the road-edge term
    starts, m. A vehicle centred in an outer lane has 0.8 m."""
    effective_nominal: bool = False
    """DMPS variants: the sampled acceleration is clipped to what the dynamics can do at the agent's
    speed (``effective_action``) before the safety layer, and recorded so. An agent at top speed
    commanding more sits where the true cost is flat in the command, and there the correction found
    no brake (docs/RESULTS.md, thirteenth session). False: the shipped models."""
    vehicle_steer_step: float = 1.0
    """Scale of the correction's step on the vehicles' steering, relative to ``dmps_alpha`` (0: the
    correction moves only their acceleration). The critic's targets say nothing of the road edge, and at
    a larger step its steering gradient led most vehicles off the road (docs/RESULTS.md, fourteenth
    session). 1: the paper's step on every component, the shipped models."""
    robot_step: float = 1.0
    """Scale of the correction's step on the robots' acceleration, relative to ``dmps_alpha`` (1: the
    shipped models). Trained at ``dmps_alpha=3`` with the steering step 0 and the robots' at 1 or 1/3,
    no vehicle learnt to move (docs/RESULTS.md, fourteenth session)."""
    effective_mean: bool = False
    """DMPS variants: the actor's predicted-cost term judges ``effective_action`` of the policy mean,
    the acceleration clipped at the speed read from the observation, with the unclipped mean's
    gradient passed straight through. With ``effective_nominal`` the latent model only ever sees
    clipped commands, so a mean beyond the clip is off its data. False: the shipped models."""
    held_coef: float = 1.0
    """Weight of the held-action critic loss (``controllers.dmps.held_action_loss``)."""
    fixed_push: float = 0.5
    """dmps-no-grad: normalised braking added when C exceeds ``push_threshold``."""
    push_threshold: float = 0.3
    checkpoint_every: int = 10
    """Iterations between checkpoints."""
    snapshot_every: int = 0
    """Iterations between weight-only snapshots ``snap<agent-steps>``, kept beside ``final`` for choosing
    among the last iterates (``scripts/select_snapshot.py``); 0: none (the shipped models)."""
    snapshot_from: float = 0.8
    """The fraction of the budget the snapshots start at."""
    compile: bool = False
    """Compile the simulator's heavy kernels."""

    def sim_config(self, spec: VariantSpec) -> SimConfig:
        """The simulator these settings train (and evaluate) the variant ``spec`` in."""
        cfg = sim_config_for(
            spec,
            SimConfig(
                lidar_beams=self.lidar_beams,
                encounter_features=self.encounter_features,
                object_ranking=self.object_ranking,
                safety_cost="closing" if self.held_cost == "closing" else "separation",
                clock_feature=self.clock,
                crossing_features=self.crossing,
            ),
        )
        return replace(cfg, reward=replace(cfg.reward, timeout=self.timeout_penalty))

    def robot_value(self, name: str):
        """The robots' setting ``robot_<name>``, or ``name``'s where that is None."""
        own = getattr(self, f"robot_{name}")
        return getattr(self, name) if own is None else own

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"TrainArgs.variant: unknown {self.variant!r} (known: {', '.join(VARIANTS)})")
        if self.density not in DENSITIES:
            raise ValueError(f"TrainArgs.density: unknown {self.density!r}")
        for name in ("steps", "num_envs", "rollout_len", "epochs", "minibatches", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainArgs.{name} must be >= 1")
        stages = curriculum_stages(self.curriculum, self.density)  # raises on a malformed schedule
        if not 0 <= self.curriculum_mix < 1 or (self.curriculum_mix > 0 and len(stages) == 1):
            raise ValueError(
                f"TrainArgs.curriculum_mix must be in [0, 1), and above 0 only with a curriculum, got "
                f"{self.curriculum_mix} with curriculum {self.curriculum!r}"
            )
        if self.freeze_floor and not (0 < self.freeze_floor < self.freeze_recover <= 100 and len(stages) > 1):
            raise ValueError(
                f"TrainArgs.freeze_floor must be in (0, freeze_recover) with freeze_recover <= 100, and above 0 only "
                f"with a curriculum, got {self.freeze_floor}, {self.freeze_recover} with curriculum {self.curriculum!r}"
            )
        if self.freeze_window < 1:
            raise ValueError(f"TrainArgs.freeze_window must be >= 1, got {self.freeze_window}")
        if not self.lr > 0 or (self.lr_final is not None and not 0 <= self.lr_final <= self.lr):
            raise ValueError(f"TrainArgs: lr must be > 0 and lr_final in [0, lr], got {self.lr}, {self.lr_final}")
        if self.snapshot_every < 0 or not 0 <= self.snapshot_from < 1:
            raise ValueError(
                f"TrainArgs: snapshot_every must be >= 0 and snapshot_from in [0, 1), got {self.snapshot_every}, "
                f"{self.snapshot_from}"
            )
        if self.average_from is not None and not 0 <= self.average_from < 1:
            raise ValueError(f"TrainArgs.average_from must be in [0, 1) or None, got {self.average_from}")
        if self.discrete_init not in ("gaussian", "uniform"):
            raise ValueError(f"TrainArgs.discrete_init must be 'gaussian' or 'uniform', got {self.discrete_init!r}")
        if self.held_cost not in ("all", "ahead", "closing"):
            raise ValueError(f"TrainArgs.held_cost must be 'all', 'ahead' or 'closing', got {self.held_cost!r}")
        if self.held_buffer < 0 or self.held_batch < 1:
            raise ValueError(
                f"TrainArgs: held_buffer must be >= 0 and held_batch >= 1, got {self.held_buffer}, {self.held_batch}"
            )
        if self.held_steering not in ("random", "executed"):
            raise ValueError(f"TrainArgs.held_steering must be 'random' or 'executed', got {self.held_steering!r}")
        if self.road_cost < 0 or not self.road_margin_m > 0:
            raise ValueError(
                f"TrainArgs: road_cost must be >= 0 and road_margin_m > 0, got {self.road_cost}, {self.road_margin_m}"
            )
        if self.dmps_horizon is not None and self.dmps_horizon < 1:
            raise ValueError(f"TrainArgs.dmps_horizon must be >= 1 or None, got {self.dmps_horizon}")
        if not (self.vehicle_steer_step >= 0 and self.robot_step >= 0):
            raise ValueError(
                f"TrainArgs: vehicle_steer_step and robot_step must be >= 0, got {self.vehicle_steer_step}, "
                f"{self.robot_step}"
            )
        if not (0 < self.gamma <= 1 and 0 < self.robot_value("gamma") <= 1):
            raise ValueError(
                f"TrainArgs: gamma and robot_gamma must be in (0, 1], got {self.gamma}, {self.robot_gamma}"
            )
        if not (self.effective_bound_coef >= 0 and self.robot_value("effective_bound_coef") >= 0):
            raise ValueError(
                "TrainArgs: effective_bound_coef and robot_effective_bound_coef must be >= 0, got "
                f"{self.effective_bound_coef}, {self.robot_effective_bound_coef}"
            )
        if not (self.team_progress >= 0 and self.robot_value("team_progress") >= 0):
            raise ValueError(
                "TrainArgs: team_progress and robot_team_progress must be >= 0, got "
                f"{self.team_progress}, {self.robot_team_progress}"
            )
        if not 0 <= self.team_progress_from < 1:
            raise ValueError(f"TrainArgs.team_progress_from must be in [0, 1), got {self.team_progress_from}")
        if not self.safety_tolerance >= 0:
            raise ValueError(f"TrainArgs.safety_tolerance must be >= 0, got {self.safety_tolerance}")
        if self.robot_safety_horizon is not None and self.robot_safety_horizon < 1:
            raise ValueError(f"TrainArgs.robot_safety_horizon must be >= 1 or None, got {self.robot_safety_horizon}")
        spec, h = variant_spec(self.variant), model_horizon(self)
        if spec.uses_dmps_model and self.rollout_len < h + 2:
            raise ValueError(f"TrainArgs.rollout_len must be >= {h + 2} for {self.variant} (horizon {h} + 2)")


def override_horizon(variant_horizon: int, dmps_horizon: int | None) -> int:
    """``TrainArgs.dmps_horizon`` over a variant's H, except dmps-no-pred's H = 1, which is what it ablates."""
    return variant_horizon if dmps_horizon is None or variant_horizon == 1 else dmps_horizon


def model_horizon(args: TrainArgs) -> int:
    """The DMPS horizon H a run trains and its checkpoint runs with (``TrainArgs.dmps_horizon``)."""
    return override_horizon(variant_spec(args.variant).horizon, args.dmps_horizon)


def curriculum_stages(spec: str, final: str) -> list[tuple[str, float]]:
    """``"light:0.3,medium:0.2"`` -> [("light", 0.3), ("medium", 0.5), (final, 1.0)]: each density
    with the fraction of the budget at which its stage ends. Raises ValueError naming the problem."""
    stages, end = [], 0.0
    for part in filter(None, (p.strip() for p in spec.split(","))):
        name, sep, share = part.partition(":")
        if not sep or name not in DENSITIES:
            raise ValueError(f"TrainArgs.curriculum: expected DENSITY:FRACTION items, got {part!r}")
        try:
            frac = float(share)
        except ValueError:
            raise ValueError(f"TrainArgs.curriculum: {share!r} is not a number") from None
        if not frac > 0:
            raise ValueError(f"TrainArgs.curriculum: the share of {name!r} must be > 0")
        end += frac
        stages.append((name, end))
    if end >= 1.0:
        raise ValueError(f"TrainArgs.curriculum: the stages take {end:.2f} of the budget; leave some for {final!r}")
    if any(DENSITIES[name][0] > DENSITIES[final][0] or DENSITIES[name][1] > DENSITIES[final][1] for name, _ in stages):
        raise ValueError(f"TrainArgs.curriculum: every stage must fit {final!r}'s slots")
    return [*stages, (final, 1.0)]


def class_success_means(history: list[dict], window: int) -> dict[str, float]:
    """``{"v": ..., "r": ...}``: each class's training success, percent, averaged over the last ``window``
    history rows; rows where none of the class ended (NaN), or that predate the per-class counters, are
    skipped (NaN when none is left)."""
    means = {}
    for c in ("v", "r"):
        xs = [row.get(f"{c}/success_rate", math.nan) for row in history[-window:]]
        xs = [x for x in xs if not math.isnan(x)]
        means[c] = sum(xs) / len(xs) if xs else math.nan
    return means


def freeze_fallback(history: list[dict], falling_back: bool, floor: float, recover: float, window: int) -> bool:
    """The freeze guard's state after the last row of ``history`` (``TrainArgs.freeze_floor``): whether the
    next scenarios come from the curriculum's first density. It starts when the vehicles' or the robots'
    training success, averaged over the last ``window`` rows (iterations where none of the class ended are
    skipped), is below ``floor``, and ends once both classes are back at ``recover``."""
    if not floor or not history:
        return falling_back
    means = class_success_means(history, window)
    if falling_back:
        return any(m < recover for m in means.values() if not math.isnan(m))
    return any(m < floor for m in means.values() if not math.isnan(m))


def mixed_in(index: int, share: float) -> bool:
    """Whether scenario ``index`` is one of the ``share`` drawn from the curriculum's first density
    (``TrainArgs.curriculum_mix``): a uniform draw fixed by the index, independent of the scenario's own."""
    if share <= 0:
        return False
    gen = torch.Generator().manual_seed(index ^ 0x5DEECE66D)
    return float(torch.rand((), generator=gen)) < share


def team_credit(
    reward: torch.Tensor,
    progress: torch.Tensor,
    acted: torch.Tensor,
    coef: float | torch.Tensor,
    centred: bool = False,
    moving_only: bool = False,
) -> torch.Tensor:
    """(B, N) rewards plus ``coef`` (a number, or (N,) per slot) times the mean progress term over the
    agents that acted in each scene (added to the agents that acted).

    ``centred``: minus that mean's average over the B scenes that have an agent acting, so that the
    credit rewards a scene for more progress than the batch's and, on average, adds nothing per step.
    Uncentred, it adds about the mean progress per step to every agent, which offsets the time penalty
    (``RewardConfig.time_per_step``) and pays an agent for standing while others move.

    ``moving_only``: only agents whose own progress term is positive in the step get the credit, so a
    standing agent is not paid for others' progress, while a slow one still is."""
    n = acted.sum(-1, keepdim=True)
    mean = torch.where(acted, progress, 0.0).sum(-1, keepdim=True) / n.clamp_min(1)
    if centred:
        live = n > 0
        mean = mean - torch.where(live, mean, 0.0).sum() / live.sum().clamp_min(1)
    gets = acted & (progress > 0) if moving_only else acted
    return torch.where(gets, reward + coef * mean, reward)


class Agents(nn.Module):
    """Everything trained: per-class actors and critics, value norms, and the DMPS model."""

    def __init__(
        self, args: TrainArgs, obs_dim: int, n_slots: int, discrete: bool, horizon: int, zero_accel_norm: float = 0.0
    ):
        """``horizon``: the variant's H (``VariantSpec.horizon``), which ``args.dmps_horizon`` overrides
        (``model_horizon``); ``zero_accel_norm``: a vehicle's zero acceleration in normalised units."""
        super().__init__()
        horizon = override_horizon(horizon, args.dmps_horizon)
        g = n_slots * N_PROPRIO
        self.discrete = discrete
        if discrete:
            self.actor_v = CategoricalActor(obs_dim, len(vehicle_actions()), args.hidden)
            self.actor_r = CategoricalActor(obs_dim, len(robot_actions()), args.hidden)
            if args.discrete_init == "gaussian":
                v_logits, r_logits = initial_discrete_logits(args)
                with torch.no_grad():
                    self.actor_v.net[-1].bias.copy_(v_logits)
                    self.actor_r.net[-1].bias.copy_(r_logits)
        else:
            # Start the vehicles coasting: the normalised action 0 is the middle of [-8, 4] m/s^2,
            # a 2 m/s^2 brake, which would make "stand still" the policy every run starts from.
            self.actor_v = GaussianActor(
                obs_dim, 2, args.hidden, (args.log_std_init, args.steer_log_std_init), (zero_accel_norm, 0.0)
            )
            self.actor_r = GaussianActor(obs_dim, 1, args.hidden, args.robot_log_std_init)
        self.critic_v = Critic(obs_dim, g, args.hidden)
        self.critic_r = Critic(obs_dim, g, args.hidden)
        self.vnorm_v, self.vnorm_r = ValueNorm(), ValueNorm()
        self.dmps_cfg = DMPSConfig(
            obs_dim=obs_dim,
            latent_dim=args.dmps_latent,
            hidden_dim=args.dmps_hidden,
            horizon=horizon,
            alpha=args.dmps_alpha,
        )
        self.dmps = DMPSModel(self.dmps_cfg)


def gaussian_logits(actions: torch.Tensor, std: tuple[float, float]) -> torch.Tensor:
    """(K,) logits of a zero-mean Gaussian with per-component ``std`` on the (K, 2) physical actions,
    centred so that their mean is 0 (``TrainArgs.discrete_init``)."""
    logits = -0.5 * (actions / torch.tensor(std, dtype=actions.dtype)).square().sum(-1)
    return logits - logits.mean()


def initial_discrete_logits(args: TrainArgs) -> tuple[torch.Tensor, torch.Tensor]:
    """AM-MAPPO's initial vehicle and robot logits: the continuous actors' initial Gaussians (their
    log stds are in normalised units, half an action range each) on the discrete action sets."""
    vp, rp = VehicleParams(), RobotParams()
    v_std = (
        math.exp(args.log_std_init) * 0.5 * (vp.accel_max_mps2 - vp.accel_min_mps2),
        math.exp(args.steer_log_std_init) * vp.steer_max_rad,
    )
    r_std = (math.exp(args.robot_log_std_init) * 0.5 * (rp.accel_max_mps2 - rp.accel_min_mps2), 1.0)
    return gaussian_logits(vehicle_actions(), v_std), gaussian_logits(robot_actions(), r_std)


def global_state(obs: torch.Tensor) -> torch.Tensor:
    """(B, N, N * 14): every slot's proprioception, shared by all agents of a scenario."""
    b, n, _ = obs.shape
    return obs[..., :N_PROPRIO].reshape(b, 1, n * N_PROPRIO).expand(b, n, n * N_PROPRIO)


@dataclass
class Rollout:
    obs: list
    glob: list
    act: list
    """Policy outputs: normalised sample (continuous) or action index (discrete)."""
    exec_norm: list
    """Executed action, normalised units (after any safety correction)."""
    logp: list
    value: list
    reward: list
    acted: list
    valid_next: list
    cost: list
    masks_v: list
    masks_r: list
    corrected: list
    snaps: list
    """Per step (and once after the last): the physical state the held-action targets start from."""
    start_agent_steps: int = 0
    """The trainer's agent-steps when the rollout began (the learning rate's point of the budget)."""


def effective_action(
    a: torch.Tensor, low: torch.Tensor, high: torch.Tensor, speed: torch.Tensor, speed_max: torch.Tensor, dt: float
) -> torch.Tensor:
    """Normalised actions (..., 2) with the acceleration clipped to ``[-v / dt, (v_max - v) / dt]``.

    The dynamics clamp the speed to ``[0, v_max]``, so any command beyond these moves the agent exactly
    as the clipped one does, for one step and for a command held over the horizon. Beyond them the
    simulator's cost is flat in the command, and a critic's dC/da there is noise."""
    phys = denormalize_action(a, low, high)
    slowest, fastest = _reachable_accel(speed, speed_max, dt)
    acc = torch.minimum(torch.maximum(phys[..., 0], slowest), fastest)
    return normalize_action(torch.stack((acc, phys[..., 1]), -1), low, high)


def _reachable_accel(speed: torch.Tensor, speed_max: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(-v / dt, (v_max - v) / dt)``, m/s^2: beyond these the dynamics' speed clamp makes commands alike."""
    return -speed / dt, (speed_max - speed) / dt


def effective_accel_bounds(
    speed: torch.Tensor, speed_max: torch.Tensor, accel_min: torch.Tensor, accel_max: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised bounds ``(lo, hi)`` of the acceleration commands that move the agent differently at
    ``speed``: ``[max(-v / dt, a_min), min((v_max - v) / dt, a_max)]`` mapped as ``normalize_action`` maps
    ``[a_min, a_max]`` onto [-1, 1]."""
    slowest, fastest = _reachable_accel(speed, speed_max, dt)
    lo = torch.maximum(slowest, accel_min)
    hi = torch.minimum(fastest, accel_max)
    span = accel_max - accel_min
    return 2.0 * (lo - accel_min) / span - 1.0, 2.0 * (hi - accel_min) / span - 1.0


def new_episode_stats() -> dict:
    """The counters of the episodes that end in one iteration; agents and finishers per class (``v_``/``r_``)."""
    return {"collided": 0, "return_sum": 0.0, **{f"{c}_{k}": 0 for c in "vr" for k in ("agents", "finished")}}


def episode_rates(s: dict) -> dict:
    """The history row's episode figures from ``new_episode_stats``'s counters: NaN where no episode ended (for a
    class: no agent of it was spawned), so that a class that stands while the other drives shows in the log."""
    n, done = s["v_agents"] + s["r_agents"], s["v_finished"] + s["r_finished"]

    def pct(k: int, m: int) -> float:
        return 100.0 * k / m if m else math.nan

    return {
        "episode_agents": n,
        "collision_rate": pct(s["collided"], n),
        "success_rate": pct(done, n),
        "mean_return": s["return_sum"] / n if n else math.nan,
        "v/success_rate": pct(s["v_finished"], s["v_agents"]),
        "r/success_rate": pct(s["r_finished"], s["r_agents"]),
    }


def step_mask(used: torch.Tensor, is_vehicle: torch.Tensor, steer_step: float, robot_step: float) -> torch.Tensor:
    """The mask ``controllers.dmps.correct`` takes, (..., 2), scaled per component: ``correct`` multiplies
    dC/da by it, so the vehicles' steering steps ``steer_step`` times alpha and the robots' acceleration
    ``robot_step`` times (``TrainArgs.vehicle_steer_step``, ``robot_step``). used (..., 2): 1 for the
    components the agent uses; is_vehicle (...)."""
    scale = torch.where(is_vehicle[..., None], torch.tensor([1.0, steer_step]), torch.tensor([robot_step, 0.0])).to(
        used.dtype
    )
    return used * scale


def road_edge_cost(
    pos: torch.Tensor, heading: torch.Tensor, half: torch.Tensor, weight: float, margin_m: float
) -> torch.Tensor:
    """``weight * relu(1 - gap / margin_m)`` of vehicle boxes, with ``gap`` the distance from the box's
    outermost corner to the road edge (|y| = ``ROAD_EDGE_Y_M``; negative once a corner is off the road,
    where ``sim.step`` ends the vehicle). pos (..., 2), heading (...), half (..., 2) -> (...)."""
    corner_y = box_corners(pos, heading, half)[..., 1].abs().amax(-1)
    return weight * torch.relu(1.0 - (ROAD_EDGE_Y_M - corner_y) / margin_m)


def held_action_costs(
    cfg: SimConfig,
    batch,
    agent: torch.Tensor,
    ego: dict[str, torch.Tensor],
    phys: torch.Tensor,
    others_at: Callable[[int], tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]],
    horizon: int,
    held_cost: str = "closing",
    cost_scale: float = 1.0,
    road_cost: float = 0.0,
    road_margin_m: float = 0.5,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth costs at steps 1..H of S agents, each holding K physical actions.

    The agent moves under the simulator's own dynamics with the action held; the others are wherever
    ``others_at`` puts them (``Trainer.held_targets``: their recorded trajectories).

    Args:
        batch: the scenario batch (slot classes and footprints); agent: (S,) slot of each agent.
        ego: the agents' state now, (S, ...) each: ``pos``, ``heading``, ``speed``, ``s`` (arc length),
            ``entry`` and ``route_heading`` (a robot's straight path).
        phys: (S, K, 2) held physical actions.
        others_at: k -> (pos (S, N, 2), heading (S, N), present (S, N), ok (S,)): every slot at step k,
            which of them count, and whether step k exists at all.
        held_cost: ``closing``, ``ahead`` or ``all`` (``TrainArgs.held_cost``).
        road_cost, road_margin_m: a vehicle's cost is at least ``road_edge_cost`` (``TrainArgs.road_cost``).

    Returns:
        target (S, K, H), times ``cost_scale``, and valid (S, K, H).
    """
    from sim.dynamics import path_pose, path_step, vehicle_step
    from sim.geometry import signed_distance
    from sim.reward import pair_weights
    from sim.safety import closing_factor

    i, k_n = agent, phys.shape[1]
    n_s = len(i)
    vc, rc = cfg.vehicle, cfg.robot
    pos = ego["pos"][:, None].expand(-1, k_n, -1)
    hd = ego["heading"][:, None].expand(-1, k_n)
    v = ego["speed"][:, None].expand(-1, k_n)
    s_arc = ego["s"][:, None].expand(-1, k_n)
    entry, rhd = ego["entry"][:, None], ego["route_heading"][:, None]
    veh = batch.is_vehicle[i]  # (S,)
    half = batch.half_extent_m
    w_all, d_all = pair_weights(batch.is_vehicle, cfg.reward, pos.dtype)
    w, d_safe = w_all[i], d_all[i]  # (S, N)
    v_ref = 0.5 * slot_speed_max(cfg, veh)  # (S,) as sim.safety
    target = torch.zeros(n_s, k_n, horizon)
    valid = torch.zeros(n_s, k_n, horizon, dtype=torch.bool)
    for k in range(1, horizon + 1):
        pv, hv, vv = vehicle_step(pos, hd, v, phys[..., 0], phys[..., 1], vc.wheelbase_m, vc.speed_max_mps, cfg.dt_s)
        sr, vr = path_step(s_arc, v, phys[..., 0], rc.speed_max_mps, cfg.dt_s)
        pr = path_pose(entry, rhd, sr)
        m = veh[:, None]
        pos = torch.where(m[..., None], pv, pr)
        hd = torch.where(m, hv, rhd.expand(-1, k_n))
        v = torch.where(m, vv, vr)
        s_arc = torch.where(m, s_arc, sr)
        o_pos, o_heading, others, ok = others_at(k)
        e_ego = torch.stack((torch.cos(hd), torch.sin(hd)), -1)  # (S, K, 2)
        rel = o_pos[:, None] - pos[:, :, None]  # (S, K, N, 2)
        if held_cost == "ahead":  # only agents whose centre is in front of the ego's
            pair_w = ((rel * e_ego[:, :, None]).sum(-1) >= 0.0).float()
        elif held_cost == "closing":  # sim.safety's kappa with the held motion
            pair_w = closing_factor(rel, (v[..., None] * e_ego)[:, :, None], v_ref[:, None, None])
        else:
            pair_w = torch.ones(n_s, k_n, half.shape[0])
        box = (pos[:, :, None], hd[:, :, None], half[i][:, None, None])
        sd = signed_distance(*box, o_pos[:, None], o_heading[:, None], half[None, None])  # (S, K, N)
        cost = torch.where(others[:, None], pair_w * w[:, None] * torch.relu(1.0 - sd / d_safe[:, None]), 0.0)
        step_cost = cost.amax(-1)
        if road_cost > 0:
            road = road_edge_cost(pos, hd, half[i][:, None], road_cost, road_margin_m)
            step_cost = torch.where(veh[:, None], torch.maximum(step_cost, road), step_cost)
        target[..., k - 1] = step_cost * cost_scale
        valid[..., k - 1] = ok[:, None].expand(-1, k_n)
    return target, valid


class Trainer:
    def __init__(self, args: TrainArgs):
        self.args = args
        self.spec = variant_spec(args.variant)
        self.cfg = args.sim_config(self.spec)
        torch.manual_seed(args.seed)
        self.gen = torch.Generator().manual_seed(args.seed)
        n_v, n_r = DENSITIES[args.density]
        self.stages = curriculum_stages(args.curriculum, args.density)
        self.stage = 0
        """Index of the curriculum stage reached."""
        self.falling_back = False
        """The freeze guard's fallback to the first density is on (``TrainArgs.freeze_floor``)."""
        self.env = IntersectionEnv(self.cfg, n_v, n_r, compile=args.compile)
        self.nv = n_v
        low, high = self.env.stepper.low, self.env.stepper.high
        zero_accel = float(normalize_action(torch.zeros(1, 2), low[0], high[0])[0, 0])
        self.agents = Agents(
            args, self.env.obs_dim, self.env.n_slots, self.spec.discrete, self.spec.horizon, zero_accel
        )
        self.horizon = self.agents.dmps_cfg.horizon
        """H after ``TrainArgs.dmps_horizon`` (``override_horizon``)."""
        policy_params = [p for n, p in self.agents.named_parameters() if not n.startswith("dmps.")]
        self.opt = torch.optim.Adam(policy_params, lr=args.lr, eps=1e-5)
        self.dmps_opt = torch.optim.Adam(self.agents.dmps.parameters(), lr=args.dmps_lr)
        self.low, self.high = self.env.stepper.low, self.env.stepper.high
        used = (self.high > self.low).float()  # (N, 2) used components
        self.mask = step_mask(used, self.env.is_vehicle, args.vehicle_steer_step, args.robot_step)
        self.gamma = torch.where(self.env.is_vehicle, args.gamma, args.robot_value("gamma"))  # (N,) per class
        team = torch.where(self.env.is_vehicle, args.team_progress, args.robot_value("team_progress"))
        self.team = team if bool(team.any()) else None
        """(N,) ``team_progress`` per slot's class; None when team credit is off."""
        self.speed_max = slot_speed_max(self.cfg, self.env.is_vehicle)
        self.iteration = 0
        self.agent_steps = 0
        self.next_scenario = 0
        self.history: list[dict] = []
        self.held_replay: tuple[torch.Tensor, ...] | None = None
        """The held-action replay (``TrainArgs.held_buffer``): obs, held, target, valid."""
        self.wall_s = 0.0
        self.average: dict[str, torch.Tensor] | None = None
        """The running mean of the agents' weights (``TrainArgs.average_from``); None before it starts."""
        self.averaged = 0
        """Iterations in ``average``."""
        self.episode_stats = new_episode_stats()
        self.episode_id = torch.zeros(args.num_envs, dtype=torch.long)
        self.obs: torch.Tensor | None = None
        """(B, N, O) the observations the next step acts on; None before the scenes start."""

    # --- scenarios
    def density_now(self) -> str:
        """The density scenarios are drawn from at the current point of the budget (``curriculum``).

        Stages only advance: a run resumed with a longer budget does not go back to lighter traffic."""
        done = self.agent_steps / self.args.steps
        due = next(i for i, (_, end) in enumerate(self.stages) if done < end or end == 1.0)
        self.stage = max(self.stage, due)
        return self.stages[self.stage][0]

    def update_guard(self) -> None:
        """After an iteration's history row: the freeze guard's state for the next scenarios. It watches
        only the final stage; its rows before that stage do not count."""
        a = self.args
        in_final = [row for row in self.history if row["density"] == a.density]
        if self.stage == len(self.stages) - 1:
            self.falling_back = freeze_fallback(
                in_final, self.falling_back, a.freeze_floor, a.freeze_recover, a.freeze_window
            )

    def team_coef(self) -> torch.Tensor | None:
        """(N,) ``team_progress`` per slot's class at the current point of the budget; None while it is
        off (all zero, or before ``team_progress_from``)."""
        started = self.agent_steps >= self.args.team_progress_from * self.args.steps
        return self.team if started else None

    def _scenario(self):
        index = self.args.seed * 1_000_003 + self.next_scenario
        density = self.density_now()
        if self.stage == len(self.stages) - 1 and (self.falling_back or mixed_in(index, self.args.curriculum_mix)):
            density = self.stages[0][0]
        s = generate(density, index)
        self.next_scenario += 1
        return s

    def reset_all(self):
        self.obs = self.env.reset([self._scenario() for _ in range(self.args.num_envs)])
        self.ep_return = torch.zeros(self.args.num_envs, self.env.n_slots)

    def restart_scene(self, i: int) -> torch.Tensor:
        """Scene ``i`` restarts with the next scenario and a fresh return; returns the batch's observations."""
        obs = self.env.reset_at(i, self._scenario())
        self.episode_id[i] += 1
        self.ep_return[i] = 0.0
        return obs

    def scenes(self) -> dict:
        """The scenes in flight: the simulator's batch and state, the observations the next step acts
        on, each scene's running return and episode counter. ``latest`` carries them, so that a resumed
        run goes on with the same episodes and is bit-identical to one never stopped."""
        env = self.env
        return {
            "batch": {f.name: getattr(env.batch, f.name) for f in dataclasses.fields(env.batch)},
            "state": {f.name: getattr(env.state, f.name) for f in dataclasses.fields(env.state)},
            "obs": self.obs,
            "ep_return": self.ep_return,
            "episode_id": self.episode_id,
        }

    def restore_scenes(self, saved: dict) -> None:
        """Puts back the scenes ``scenes`` saved. Raises ``CheckpointError`` when they do not fit this
        simulator (other fields or shapes)."""
        want = {"batch": ScenarioBatch, "state": SimState}
        for key, cls in want.items():
            names = {f.name for f in dataclasses.fields(cls)}
            if set(saved[key]) != names:
                raise checkpoint.CheckpointError(
                    f"{self.args.out}: the checkpoint's scenes hold {key} fields {sorted(saved[key])}, this simulator "
                    f"has {sorted(names)}"
                )
        shape = (self.args.num_envs, self.env.n_slots)
        if tuple(saved["obs"].shape) != (*shape, self.env.obs_dim):
            raise checkpoint.CheckpointError(
                f"{self.args.out}: the checkpoint's scenes have observations of shape {tuple(saved['obs'].shape)}, "
                f"this run's are {(*shape, self.env.obs_dim)}"
            )
        self.env.batch = ScenarioBatch(**saved["batch"])
        self.env.state = SimState(**saved["state"])
        self.obs, self.ep_return, self.episode_id = saved["obs"], saved["ep_return"], saved["episode_id"]

    # --- acting
    @torch.no_grad()
    def act(self, obs: torch.Tensor):
        nv = self.nv
        a = self.agents
        glob = global_state(obs)
        value = torch.cat((a.critic_v(obs[:, :nv], glob[:, :nv]), a.critic_r(obs[:, nv:], glob[:, nv:])), 1)
        if self.spec.discrete:
            mv, mr = action_mask(self.env.batch, self.env.state, self.cfg)
            any_v, any_r = mv.any(-1, keepdim=True), mr.any(-1, keepdim=True)
            dv = a.actor_v.dist(obs[:, :nv], mv | ~any_v)
            dr = a.actor_r.dist(obs[:, nv:], mr | ~any_r)
            iv, ir = dv.sample(), dr.sample()
            logp = torch.cat((dv.log_prob(iv), dr.log_prob(ir)), 1)
            # Every action forbidden: full braking, whatever was sampled.
            iv_exec = torch.where(any_v[..., 0], iv, VEHICLE_BRAKE_INDEX)
            ir_exec = torch.where(any_r[..., 0], ir, ROBOT_BRAKE_INDEX)
            phys = torch.cat((vehicle_actions()[iv_exec], robot_actions()[ir_exec]), 1)
            act = torch.cat((iv, ir), 1)
            return act, phys, normalize_action(phys, self.low, self.high), logp, value, glob, (mv, mr), None
        dv, dr = a.actor_v.dist(obs[:, :nv]), a.actor_r.dist(obs[:, nv:])
        sv, sr = dv.sample(), dr.sample()
        logp = torch.cat((dv.log_prob(sv).sum(-1), dr.log_prob(sr).sum(-1)), 1)
        act = torch.cat((sv, torch.cat((sr, torch.zeros_like(sr)), -1)), 1)  # (B, N, 2) normalised
        exec_norm = act.clamp(-1.0, 1.0)
        if self.args.effective_nominal and self.spec.uses_dmps_model:
            st = self.env.state
            eff = effective_action(exec_norm, self.low, self.high, st.speed_mps, self.speed_max, self.cfg.dt_s)
            exec_norm = torch.where(st.active[..., None], eff, exec_norm)
        corrected = None
        if self.spec.correction != "none":
            exec_norm, corrected = self._safety(obs, exec_norm)
        phys = denormalize_action(exec_norm, self.low, self.high)
        return act, phys, exec_norm, logp, value, glob, None, corrected

    def _safety(self, obs: torch.Tensor, a: torch.Tensor):
        active = self.env.state.active
        if self.spec.correction == "gradient":
            res = correct(self.agents.dmps, obs, a, self.mask)
            out = res.corrected
        else:  # fixed push: brake by a fixed amount when the predicted cost is high
            cost = self.agents.dmps.trajectory_cost(obs, a)
            push = torch.zeros_like(a)
            push[..., 0] = -self.args.fixed_push
            out = torch.where((cost > self.args.push_threshold)[..., None], (a + push).clamp(-1, 1), a)
        out = torch.where(active[..., None], out, a)
        moved = ((out - a).abs().sum(-1) > 1e-6) & active
        return out, moved

    # --- rollout
    def rollout(self) -> Rollout:
        r = Rollout(*[[] for _ in range(14)], start_agent_steps=self.agent_steps)
        keep_snaps = self.spec.uses_dmps_model and self.args.held_samples > 0
        for _ in range(self.args.rollout_len):
            obs = self.obs
            if keep_snaps:
                r.snaps.append(self._snapshot())
            act, phys, exec_norm, logp, value, glob, masks, corrected = self.act(obs)
            res = self.env.step(phys)
            acted = res.acted
            cost = res.info.safety_cost
            if self.spec.uses_dmps_model and self.args.road_cost > 0:  # before any scene is reset below
                st = self.env.state
                road = road_edge_cost(
                    st.pos_m, st.heading_rad, self.env.batch.half_extent_m, self.args.road_cost, self.args.road_margin_m
                )
                cost = torch.where(self.env.is_vehicle, torch.maximum(cost, road), cost)
            reward = res.reward
            team = self.team_coef()
            if team is not None:
                a = self.args
                reward = team_credit(
                    reward, res.terms["progress"], acted, team, a.team_progress_centred, a.team_progress_moving
                )
            self.ep_return += torch.where(acted, reward, 0.0)
            next_obs = res.obs
            valid_next = self.env.state.active.clone()
            done_envs = torch.nonzero(res.done)[:, 0].tolist()
            for i in done_envs:
                self._log_episode(i)
                next_obs = self.restart_scene(i)
                valid_next[i] = False  # the slot holds a new agent now
            for lst, v in zip(
                (r.obs, r.glob, r.act, r.exec_norm, r.logp, r.value, r.reward, r.acted, r.valid_next, r.cost),
                (obs, glob, act, exec_norm, logp, value, reward, acted, valid_next, cost),
                strict=True,
            ):
                lst.append(v)
            if masks is not None:
                r.masks_v.append(masks[0])
                r.masks_r.append(masks[1])
            if corrected is not None:
                r.corrected.append(corrected)
            self.obs = next_obs
            self.agent_steps += self.args.num_envs * self.env.n_slots
        self.last_obs = self.obs
        if keep_snaps:
            r.snaps.append(self._snapshot())
        return r

    def _snapshot(self) -> dict:
        st, b = self.env.state, self.env.batch
        return {
            "pos": st.pos_m.clone(),
            "heading": st.heading_rad.clone(),
            "speed": st.speed_mps.clone(),
            "s": st.s_m.clone(),
            "active": st.active.clone(),
            "entry": b.entry_xy_m.clone(),
            "route_heading": b.route_heading_rad.clone(),
            "episode": self.episode_id.clone(),
        }

    @torch.no_grad()
    def held_targets(self, r: Rollout):
        """Ground-truth costs when a sampled agent holds an action over the horizon.

        The agent moves under the simulator's own dynamics with the action held; every other agent
        follows its recorded trajectory of this rollout (their reaction is left out). The cost at
        each step is the simulator's safety cost (``sim.safety``) of the agent's box against the
        others' boxes. Returns obs (S, O), held (S, K, 2), target (S, K, H), valid (S, K, H).
        """
        args, h = self.args, self.horizon
        snap = {k: torch.stack([sn[k] for sn in r.snaps]) for k in r.snaps[0]}  # (T+1, B, N, ...)
        t_len = len(r.snaps) - 1
        active = snap["active"][:t_len]
        cand = torch.nonzero(active)  # (M, 3): t, b, i
        if len(cand) == 0:
            return None
        # Half of the samples from critical states: a cost above zero within the horizon on the
        # executed trajectory. Elsewhere the cost is 0 for every held action and teaches little.
        cost = torch.stack(r.cost)  # (T, B, N), cost after step t
        ahead = torch.stack([cost[k : k + h].amax(0) for k in range(t_len)])  # (T, B, N)
        crit = torch.nonzero(active & (ahead > 0))
        n_crit = min(len(crit), args.held_samples // 2)
        pick = torch.cat(
            (
                crit[torch.randperm(len(crit), generator=self.gen)[:n_crit]],
                cand[torch.randperm(len(cand), generator=self.gen)[: args.held_samples - n_crit]],
            )
        )
        t, b, i = pick[:, 0], pick[:, 1], pick[:, 2]
        n_s, k_n = len(pick), args.held_actions
        held = torch.rand(n_s, k_n, 2, generator=self.gen) * 2.0 - 1.0
        executed = torch.stack(r.exec_norm)[t, b, i]  # (S, 2)
        held[:, 0] = executed
        if args.held_steering == "executed":
            held[..., 1] = executed[:, None, 1]
        veh = self.env.is_vehicle[i]  # (S,)
        held[..., 1] = torch.where(veh[:, None], held[..., 1], 0.0)
        phys = denormalize_action(held, self.low[i][:, None], self.high[i][:, None])  # (S, K, 2)
        slots = torch.arange(self.env.n_slots)

        def others_at(k: int):
            tk = (t + k).clamp_max(t_len)
            ok = ((t + k) <= t_len) & (snap["episode"][tk, b] == snap["episode"][t, b])  # (S,)
            present = snap["active"][tk, b] & (slots[None] != i[:, None]) & ok[:, None]
            return snap["pos"][tk, b], snap["heading"][tk, b], present, ok

        ego = {key: snap[key][t, b, i] for key in ("pos", "heading", "speed", "s", "entry", "route_heading")}
        target, valid = held_action_costs(
            self.cfg,
            self.env.batch,
            i,
            ego,
            phys,
            others_at,
            h,
            args.held_cost,
            args.dmps_cost_scale,
            args.road_cost,
            args.road_margin_m,
        )
        obs = torch.stack(r.obs)[t, b, i]
        return obs, held, target, valid

    def _log_episode(self, i: int):
        st = self.env.state
        present = self.env.batch.present[i]
        spawned = present & (st.spawn_step[i] >= 0)
        s = self.episode_stats
        s["collided"] += int((st.status[i] == COLLIDED).sum())
        s["return_sum"] += float(self.ep_return[i][spawned].sum())
        for tag, part in (("v", slice(None, self.nv)), ("r", slice(self.nv, None))):
            s[f"{tag}_agents"] += int(spawned[part].sum())
            s[f"{tag}_finished"] += int((st.status[i, part] == FINISHED).sum())

    # --- learning
    def gae(self, r: Rollout):
        a = self.agents
        nv = self.nv
        with torch.no_grad():
            glob = global_state(self.last_obs)
            last_v = torch.cat(
                (a.critic_v(self.last_obs[:, :nv], glob[:, :nv]), a.critic_r(self.last_obs[:, nv:], glob[:, nv:])), 1
            )
        values = torch.stack(r.value)  # normalised
        denorm = torch.cat((a.vnorm_v.denormalize(values[..., :nv]), a.vnorm_r.denormalize(values[..., nv:])), -1)
        last = torch.cat((a.vnorm_v.denormalize(last_v[:, :nv]), a.vnorm_r.denormalize(last_v[:, nv:])), -1)
        rewards, acted = torch.stack(r.reward), torch.stack(r.acted)
        cont = torch.stack(r.valid_next).float()
        t_len = rewards.shape[0]
        adv = torch.zeros_like(rewards)
        gae = torch.zeros_like(last)
        gamma = self.gamma
        for t in reversed(range(t_len)):
            nxt = last if t == t_len - 1 else denorm[t + 1]
            delta = rewards[t] + gamma * nxt * cont[t] - denorm[t]
            gae = delta + gamma * self.args.gae_lambda * cont[t] * gae
            gae = torch.where(acted[t], gae, 0.0)
            adv[t] = gae
        returns = adv + denorm
        return adv, returns, acted

    def lr_now(self, agent_steps: int) -> float:
        """The actors' and critics' learning rate after ``agent_steps`` of the budget (``lr_final``)."""
        args = self.args
        if args.lr_final is None:
            return args.lr
        return args.lr + (args.lr_final - args.lr) * min(agent_steps / args.steps, 1.0)

    def update(self, r: Rollout) -> dict:
        args, a, nv = self.args, self.agents, self.nv
        for group in self.opt.param_groups:
            group["lr"] = self.lr_now(r.start_agent_steps)
        adv, returns, acted = self.gae(r)
        obs, glob = torch.stack(r.obs), torch.stack(r.glob)
        act, logp_old = torch.stack(r.act), torch.stack(r.logp)
        values_old = torch.stack(r.value)
        stats = {"lr": self.opt.param_groups[0]["lr"]}  # what the optimiser steps with
        groups = [
            ("v", slice(0, nv), a.actor_v, a.critic_v, a.vnorm_v),
            ("r", slice(nv, None), a.actor_r, a.critic_r, a.vnorm_r),
        ]
        batches = []
        for tag, sl, actor, critic, vnorm in groups:
            m = acted[:, :, sl]
            if not m.any():
                continue
            vnorm.update(returns[:, :, sl][m])
            g = {
                "obs": obs[:, :, sl][m],
                "glob": glob[:, :, sl][m],
                "adv": adv[:, :, sl][m],
                "ret": vnorm.normalize(returns[:, :, sl][m]),
                "logp": logp_old[:, :, sl][m],
                "v_old": values_old[:, :, sl][m],
            }
            g["act"] = act[:, :, sl][m]
            if self.spec.discrete:
                masks = torch.stack(r.masks_v if tag == "v" else r.masks_r)[m]
                g["valid"] = masks | ~masks.any(-1, keepdim=True)
            g["adv"] = (g["adv"] - g["adv"].mean()) / (g["adv"].std(correction=0) + 1e-8)
            batches.append((tag, actor, critic, g))
        for _ in range(args.epochs):
            perms = {tag: torch.randperm(len(g["adv"]), generator=self.gen) for tag, _, _, g in batches}
            for k in range(args.minibatches):
                loss = 0.0
                for tag, actor, critic, g in batches:
                    idx = torch.tensor_split(perms[tag], args.minibatches)[k]
                    if len(idx) == 0:
                        continue
                    o, gl = g["obs"][idx], g["glob"][idx]
                    if self.spec.discrete:
                        dist = actor.dist(o, g["valid"][idx])
                        lp = dist.log_prob(g["act"][idx])
                        ent = dist.entropy().mean()
                    else:
                        dist = actor.dist(o)
                        dim = 2 if tag == "v" else 1
                        lp = dist.log_prob(g["act"][idx][:, :dim]).sum(-1)
                        ent = dist.entropy().sum(-1).mean()
                        outside = torch.relu(dist.loc.abs() - 1.0).square().sum(-1).mean()
                        loss = loss + args.bound_coef * outside
                        stats[f"{tag}/mean_outside"] = float(outside.detach())
                        coef = args.effective_bound_coef if tag == "v" else args.robot_value("effective_bound_coef")
                        if coef > 0:
                            beyond = self.beyond_effective(tag, o, dist.loc[:, 0])
                            loss = loss + coef * beyond
                            stats[f"{tag}/mean_beyond_effective"] = float(beyond.detach())
                    ratio = (lp - g["logp"][idx]).exp()
                    ad = g["adv"][idx]
                    pg = -torch.minimum(ratio * ad, ratio.clamp(1 - args.clip, 1 + args.clip) * ad).mean()
                    v = critic(o, gl)
                    v_clip = g["v_old"][idx] + (v - g["v_old"][idx]).clamp(-args.clip, args.clip)
                    ret = g["ret"][idx]
                    huber = nn.functional.huber_loss
                    vl = torch.maximum(
                        huber(v, ret, reduction="none", delta=10.0), huber(v_clip, ret, reduction="none", delta=10.0)
                    ).mean()
                    loss = loss + pg + args.vf_coef * vl - args.ent_coef * ent
                    stats[f"{tag}/policy_loss"] = float(pg.detach())
                    stats[f"{tag}/value_loss"] = float(vl.detach())
                    stats[f"{tag}/entropy"] = float(ent.detach())
                    stats[f"{tag}/clip_frac"] = float(((ratio - 1).abs() > args.clip).float().mean())
                    if self.spec.uses_dmps_model and not self.spec.discrete and self.iteration > 0:
                        loss = loss + self.actor_safety_term(tag, actor, o, stats)
                if not isinstance(loss, torch.Tensor):
                    continue
                self.opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(
                    [p for grp in self.opt.param_groups for p in grp["params"]], args.max_grad_norm
                )
                self.opt.step()
        if self.spec.uses_dmps_model:
            stats.update(self.update_dmps(r))
        return stats

    def _class_speed(self, tag: str, obs: torch.Tensor) -> tuple[int, torch.Tensor, torch.Tensor]:
        """A slot of the class, its top speed, and the speed each observation gives, m/s."""
        i = 0 if tag == "v" else self.nv
        vmax = self.speed_max[i]
        return i, vmax, obs[:, PROPRIO_FEATURES.index("speed_frac")] * vmax

    def beyond_effective(self, tag: str, obs: torch.Tensor, mean_accel: torch.Tensor) -> torch.Tensor:
        """``mean (relu(lo - mu)^2 + relu(mu - hi)^2)`` of the class's normalised acceleration means
        against ``effective_accel_bounds`` at the speed the observations give (``effective_bound_coef``)."""
        i, vmax, speed = self._class_speed(tag, obs)
        lo, hi = effective_accel_bounds(speed, vmax, self.low[i, 0], self.high[i, 0], self.cfg.dt_s)
        return (torch.relu(lo - mean_accel).square() + torch.relu(mean_accel - hi).square()).mean()

    def actor_safety_term(self, tag: str, actor: nn.Module, obs: torch.Tensor, stats: dict) -> torch.Tensor:
        """The class's weighted ``mean relu(C(o, mu(o)) - safety_tolerance)`` on up to ``safety_samples``
        observations, the DMPS model frozen (module docstring); logs the mean C and the penalised part."""
        args = self.args
        obs = obs[: args.safety_samples]
        mean = actor.mean(obs)
        if tag == "r":
            mean = torch.cat((mean, torch.zeros_like(mean)), -1)
        horizon = None
        if tag == "r" and args.robot_safety_horizon is not None:
            horizon = min(args.robot_safety_horizon, self.horizon)
        mean = mean.clamp(-1, 1)
        if args.effective_mean:
            i, vmax, speed = self._class_speed(tag, obs)
            eff = effective_action(mean, self.low[i], self.high[i], speed, vmax, self.cfg.dt_s)
            mean = eff + (mean - mean.detach())  # the clipped value, the mean's own gradient
        model = self.agents.dmps
        model.requires_grad_(False)
        cost = model.trajectory_cost(obs, mean, horizon)
        model.requires_grad_(True)
        penalised = torch.relu(cost - args.safety_tolerance).mean()
        stats[f"{tag}/predicted_cost"] = float(cost.detach().mean())
        stats[f"{tag}/penalised_cost"] = float(penalised.detach())
        coef = args.vehicle_safety_coef if tag == "v" and args.vehicle_safety_coef is not None else args.safety_coef
        return coef * penalised

    def update_dmps(self, r: Rollout) -> dict:
        """Latent consistency and critic regression on this rollout's sequences."""
        obs = torch.stack(r.obs + [self.last_obs])  # (T+1, B, N, O)
        t1, b, n, o = obs.shape
        acts = torch.stack(r.exec_norm)
        cost = torch.stack(r.cost)  # cost after step t, i.e. at obs t+1
        valid = torch.stack([r.acted[0]] + r.valid_next)  # valid of obs t
        target = torch.cat((torch.zeros(1, b, n), cost), 0) * self.args.dmps_cost_scale  # obs 0: masked below
        valid = valid.clone()
        valid[0] = False
        obs, acts = obs.reshape(t1, b * n, o), acts.reshape(t1 - 1, b * n, 2)
        target, valid = target.reshape(t1, b * n), valid.reshape(t1, b * n)
        # A random subset of the agent columns that were active at all keeps this cheap.
        cols = torch.nonzero(valid.any(0))[:, 0]
        cols = cols[torch.randperm(len(cols), generator=self.gen)[: self.args.dmps_columns]]
        obs, acts, target, valid = obs[:, cols], acts[:, cols], target[:, cols], valid[:, cols]
        out = {}
        held = self.held_targets(r) if r.snaps else None
        if held is not None and self.args.held_buffer > 0:
            old = self.held_replay
            self.held_replay = (
                held
                if old is None
                else tuple(torch.cat(pair)[-self.args.held_buffer :] for pair in zip(old, held, strict=True))
            )
            out["dmps/held_replay"] = len(self.held_replay[0])
        if held is not None:
            out["dmps/held_states"] = len(held[0])
        for _ in range(self.args.dmps_passes):
            losses = dmps_losses(self.agents.dmps, obs, acts, target, valid)
            total = losses["total"]
            if held is not None:
                fit = held
                if self.held_replay is not None:
                    n_r = len(self.held_replay[0])
                    pick = torch.randperm(n_r, generator=self.gen)[: self.args.held_batch]
                    fit = tuple(x[pick] for x in self.held_replay)
                losses["held"] = held_action_loss(self.agents.dmps, *fit)
                total = total + self.args.held_coef * losses["held"]
            self.dmps_opt.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(self.agents.dmps.parameters(), 1.0)
            self.dmps_opt.step()
        out["dmps/consistency"] = float(losses["consistency"].detach())
        out["dmps/critic"] = float(losses["critic"].detach())
        if "held" in losses:
            out["dmps/held"] = float(losses["held"].detach())
            out["dmps/held_target_mean"] = float(held[2][held[3]].mean())
        if r.corrected:
            acted = torch.stack(r.acted)
            out["dmps/corrected_share"] = float(torch.stack(r.corrected)[acted].float().mean())
        return out

    # --- checkpoints
    def state(self) -> dict:
        state = {
            "agents": self.agents.state_dict(),
            "opt": self.opt.state_dict(),
            "dmps_opt": self.dmps_opt.state_dict(),
            "gen": self.gen.get_state(),
            "torch_rng": torch.get_rng_state(),
        }
        if self.obs is not None:
            state["scenes"] = self.scenes()
        if self.held_replay is not None:
            state["held_replay"] = dict(zip(HELD_FIELDS, self.held_replay, strict=True))
        if self.average is not None:
            state["average"] = self.average
        return state

    def accumulate_average(self) -> None:
        """Adds the agents' current weights to the running mean, once the budget reaches ``average_from``.
        Floating-point tensors are averaged; any other buffer is the current one."""
        start = self.args.average_from
        if start is None or self.agent_steps < start * self.args.steps:
            return
        self.averaged += 1
        now = self.agents.state_dict()
        if self.average is None:
            self.average = {k: v.detach().clone() for k, v in now.items()}
            return
        for k, v in now.items():
            if v.is_floating_point():
                self.average[k] += (v.detach() - self.average[k]) / self.averaged
            else:
                self.average[k] = v.detach().clone()

    def snapshot_due(self) -> bool:
        """Whether this iteration's weights are kept as a snapshot (``TrainArgs.snapshot_every``)."""
        a = self.args
        late = self.agent_steps >= a.snapshot_from * a.steps
        return a.snapshot_every > 0 and late and self.iteration % a.snapshot_every == 0

    def run_iteration(self) -> tuple[Rollout, dict, float]:
        """One training iteration, the part counted in ``wall_s``: a rollout, its update and the running mean
        of the weights. Returns the rollout, the update's statistics and the seconds it took."""
        t0 = time.perf_counter()
        roll = self.rollout()
        stats = self.update(roll)
        self.iteration += 1
        self.accumulate_average()
        seconds = time.perf_counter() - t0
        self.wall_s += seconds
        return roll, stats, seconds

    def record_iteration(self, roll: Rollout, stats: dict) -> dict:
        """The history row of the iteration just run; appends it, runs the freeze guard and starts the next
        iteration's episode counts."""
        row = {
            "iteration": self.iteration,
            "agent_steps": self.agent_steps,
            "wall_s": round(self.wall_s, 2),
            "density": self.density_now(),
            "fallback": self.falling_back,
            **episode_rates(self.episode_stats),
            "step_reward": float(torch.stack(roll.reward)[torch.stack(roll.acted)].mean()),
            **stats,
        }
        self.history.append(row)
        self.update_guard()
        self.episode_stats = new_episode_stats()
        return row

    def save_final(self) -> None:
        """``final``: the weights to ship, the running mean where ``average_from`` is set (and the raw
        last weights as ``last``), else the last weights."""
        if self.average is not None:
            self.save("last", weights_only=True)
        self.save("final", weights_only=True, agents=self.average)

    def info(self) -> dict:
        return {
            "args": dataclasses.asdict(self.args),
            "dmps": self.agents.dmps_cfg.to_json(),
            "obs_dim": self.env.obs_dim,
            "n_vehicles": self.nv,
            "n_slots": self.env.n_slots,
            "iteration": self.iteration,
            "agent_steps": self.agent_steps,
            "next_scenario": self.next_scenario,
            "wall_s": self.wall_s,
            "history": self.history,
            "episode_stats": self.episode_stats,
            "stage": self.stage,
            "falling_back": self.falling_back,
            "averaged": self.averaged,
        }

    def save(self, name: str = "latest", weights_only: bool = False, agents: dict | None = None) -> Path:
        """``latest`` carries everything needed to resume; ``final`` (weights_only) just the networks,
        ``agents``' weights where given, else the current ones."""
        if weights_only:
            state = {"agents": self.agents.state_dict() if agents is None else agents}
        else:
            state = self.state()
        return checkpoint.save(self.args.out, name, state, self.info())

    def restore(self, name: str = "latest") -> None:
        state, info = checkpoint.load(self.args.out, name)
        changed = resume_mismatch(self.args, info["args"])
        if changed:
            raise ResumeMismatch(
                f"{self.args.out}: the run was started with other settings; resume it with the same ones "
                f"({'; '.join(changed)}), or train into a new --out"
            )
        self.agents.load_state_dict(state["agents"])
        self.opt.load_state_dict(state["opt"])
        self.dmps_opt.load_state_dict(state["dmps_opt"])
        self.gen.set_state(state["gen"])
        torch.set_rng_state(state["torch_rng"])
        if "held_replay" in state:
            self.held_replay = tuple(state["held_replay"][k] for k in HELD_FIELDS)
        if "scenes" in state:  # checkpoints from before the twenty-seventh session: the scenes start afresh
            self.restore_scenes(state["scenes"])
        self.average = state.get("average")
        self.averaged = info.get("averaged", 0)
        for key in ("iteration", "agent_steps", "next_scenario", "wall_s", "history"):
            setattr(self, key, info[key])
        # Checkpoints from before the per-class counters hold the totals only: their other keys start at zero.
        fresh = new_episode_stats()
        self.episode_stats = fresh | {k: v for k, v in info["episode_stats"].items() if k in fresh}
        self.stage = info.get("stage", 0)  # checkpoints from before it: derived from the budget again
        self.falling_back = info.get("falling_back", False)


HELD_FIELDS = ("obs", "held", "target", "valid")
"""The held-action replay's tensors, in ``held_action_loss``'s argument order."""

RESUMABLE_CHANGES = frozenset({"steps", "out", "compile", "checkpoint_every", "snapshot_every", "snapshot_from"})
"""Settings a run may be resumed with changed: a longer budget, a moved folder, compilation and the
checkpoint and snapshot intervals change nothing of what it learns."""


class ResumeMismatch(ValueError):
    """A run resumed with settings other than those it was started with."""


def resume_mismatch(args: TrainArgs, recorded: dict) -> list[str]:
    """``name: recorded -> now`` for every setting (outside ``RESUMABLE_CHANGES``) that differs from
    the checkpoint's. Settings the checkpoint predates are not compared."""
    now = dataclasses.asdict(args)
    return [
        f"{k}: {recorded[k]!r} -> {now[k]!r}"
        for k in sorted(now)
        if k in recorded and k not in RESUMABLE_CHANGES and recorded[k] != now[k]
    ]


def write_scalars(writer, row: dict, step: int) -> None:
    """A history row's finite numbers as TensorBoard scalars at ``step`` agent-steps."""
    for k, v in row.items():
        if isinstance(v, (int, float)) and k != "iteration" and math.isfinite(v):
            writer.add_scalar(k, v, step)


def train(args: TrainArgs, resume: bool = False, progress: Callable[[dict], None] | None = None) -> Trainer:
    """Trains until ``args.steps`` agent-steps; checkpoints every few iterations and at the end."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tr = Trainer(args)
    if resume and (out / "latest.json").exists():
        tr.restore()
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(args), indent=2))
    writer = None
    try:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"))
    except ImportError:  # pragma: no cover
        pass
    if tr.obs is None:  # a new run, or one resumed from a checkpoint without its scenes
        tr.reset_all()
    while tr.agent_steps < args.steps:
        roll, stats, _ = tr.run_iteration()
        row = tr.record_iteration(roll, stats)
        if writer is not None:
            write_scalars(writer, row, tr.agent_steps)
        if progress:
            progress(row)
        if tr.iteration % args.checkpoint_every == 0:
            tr.save()
        if tr.snapshot_due():
            tr.save(f"snap{tr.agent_steps}", weights_only=True)
    tr.save()
    tr.save_final()
    if writer is not None:
        writer.close()
    return tr
