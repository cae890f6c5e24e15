"""Why AM-MAPPO's agents time out: held by the mask, or waiting by the policy's choice?

    .venv/bin/python scripts/am_stuck_diag.py CHECKPOINT_DIR DENSITY EPISODES [--seed0 S] [--json FILE]
        [--plot PNG] [--eager]

Runs the checkpoint's deterministic policy and, on every active agent-step, recomputes AM-MAPPO's
action mask (``controllers/action_mask.py``) to sort the step into one of four states:

- ``moving``: speed at or above ``STANDING_MPS``;
- ``held``: standing, the mask forbids every positive acceleration (for a vehicle at any steering
  angle; this includes the steps where it forbids everything and the agent brakes fully), and the
  policy picks none;
- ``waits``: standing, a positive acceleration allowed, and the policy picks one that is not positive;
- ``starts``: standing, and the policy picks a positive acceleration (for a policy that does not obey
  the mask, also where the mask forbids it; those steps are counted apart as well).

It prints, per class and per outcome (finished, timed out), the share of the agents' active steps in
each state and their mean speed; for the agents still on the road at the time limit, the state of their
last step; for those held then, how long they had been held without a break, and who stands nearest to
them (the other class or their own, its heading against theirs, and whether that agent is itself held),
which tells a standstill of two agents each held by the other, or a queue, from a wait. For a checkpoint
that is not AM-MAPPO the mask is only a yardstick: it says what AM-MAPPO's mask would have allowed in
the states that policy reached. ``--eager`` runs ``EagerUnderMask`` instead of the checkpoint's policy,
a controller that starts whenever the mask allows it, to tell what the mask does from what the learned
policy adds. Scenarios come from the validation seeds (20,000,000 on) by default. A diagnostic for
docs/RESULTS.md; ``--json`` writes the summary that ``am_stuck_table.py`` tabulates, and ``--plot``
draws the agents on the road at the limit in the scenario where most of them are held.
"""

from pathlib import Path

import numpy as np
import torch
from diag_args import checkpoint_parser, run_and_report, timed_out

from controllers.action_mask import (
    ROBOT_ACCELS,
    ROBOT_BRAKE_INDEX,
    VEHICLE_BRAKE_INDEX,
    action_mask,
    robot_actions,
    vehicle_actions,
)
from dmps_verify.policies import load_policy
from sim.state import ACTIVE, EMPTY

STANDING_MPS = 0.05
"""Below this an agent counts as standing: one step of full braking takes 0.8 m/s off a vehicle and 0.1 m/s
off a robot, so a braking agent passes it within a step of stopping."""
STATES = ("moving", "held", "waits", "starts")
MOVING, HELD, WAITS, STARTS = range(4)

V_POSITIVE = vehicle_actions()[:, 0] > 0
R_POSITIVE = torch.tensor(ROBOT_ACCELS) > 0


def classify(speed_mps: torch.Tensor, start_ok: torch.Tensor, accel: torch.Tensor) -> torch.Tensor:
    """(B, N) index into ``STATES`` from each slot's speed, whether the mask allows it a positive
    acceleration, and the acceleration the policy picks (physical units)."""
    standing = speed_mps < STANDING_MPS
    cat = torch.full(speed_mps.shape, MOVING, dtype=torch.long)
    cat = torch.where(standing & ~start_ok, HELD, cat)
    cat = torch.where(standing & start_ok & (accel <= 0), WAITS, cat)
    return torch.where(standing & (accel > 0), STARTS, cat)


class EagerUnderMask:
    """A reference controller under AM-MAPPO's mask that starts whenever the mask lets it: each vehicle takes
    the fastest allowed straight action (the fastest allowed action if no straight one is), each robot the
    highest allowed acceleration, and an agent with every action forbidden brakes fully, as AM-MAPPO does."""

    variant = "am-eager"

    def __init__(self, cfg):
        self.cfg = cfg
        acts = vehicle_actions()
        # straight actions rank above steered ones, then by acceleration
        self._v_rank = acts[:, 0] + 100.0 * (acts[:, 1] == 0)
        self._r_rank = robot_actions()[:, 0]

    def __call__(self, batch, state, obs):
        mv, mr = action_mask(batch, state, self.cfg)
        iv = torch.where(mv, self._v_rank, -1e9).argmax(-1)
        ir = torch.where(mr, self._r_rank, -1e9).argmax(-1)
        iv = torch.where(mv.any(-1), iv, VEHICLE_BRAKE_INDEX)
        ir = torch.where(mr.any(-1), ir, ROBOT_BRAKE_INDEX)
        return torch.cat((vehicle_actions()[iv], robot_actions()[ir]), 1).to(obs.dtype)


class Chunk:
    """Per-slot tallies of one batch of scenarios, (B, N)."""

    def __init__(self, batch, state):
        b, n = state.speed_mps.shape
        self.present = (state.status != EMPTY).clone()
        self.half = batch.half_extent_m.float().expand(b, n, 2).clone()
        self.counts = torch.zeros(b, n, len(STATES), dtype=torch.long)
        self.last = torch.full((b, n), -1, dtype=torch.long)
        self.near_dist = torch.full((b, n), float("nan"))
        self.near_vehicle = torch.zeros(b, n, dtype=torch.bool)
        self.near_state = torch.full((b, n), -1, dtype=torch.long)
        self.near_cos = torch.full((b, n), float("nan"))
        self.held_run = torch.zeros(b, n, dtype=torch.long)
        self.against_mask = torch.zeros(b, n, dtype=torch.long)
        self.speed_sum = torch.zeros(b, n, dtype=torch.float64)
        self.pose = torch.zeros(b, n, 3)


class Probe:
    """Wraps a policy; sorts each active slot's state before the step into ``STATES``."""

    def __init__(self, policy):
        self.policy = policy
        self.chunks: list[Chunk] = []
        self._batch = None

    def __call__(self, batch, state, obs):
        if batch is not self._batch:  # run_episodes starts a new batch of scenarios
            self._batch = batch
            self.chunks.append(Chunk(batch, state))
        c = self.chunks[-1]
        iv = batch.is_vehicle
        mv, mr = action_mask(batch, state, self.policy.cfg)
        action = self.policy(batch, state, obs)
        start_ok = torch.cat(((mv & V_POSITIVE).any(-1), (mr & R_POSITIVE).any(-1)), 1)  # (B, N)
        active = state.status == ACTIVE
        cat = classify(state.speed_mps, start_ok, action[..., 0])
        c.against_mask += active & ~start_ok & (action[..., 0] > 0)
        c.speed_sum += torch.where(active, state.speed_mps.to(torch.float64), 0.0)
        pose = torch.cat((state.pos_m, state.heading_rad[..., None]), -1).float()
        c.pose = torch.where(active[..., None], pose, c.pose)
        c.counts += torch.nn.functional.one_hot(cat, len(STATES)) * active[..., None]
        c.last = torch.where(active, cat, c.last)
        c.held_run = torch.where(active, torch.where(cat == HELD, c.held_run + 1, 0), c.held_run)
        # the nearest other active agent, by centre distance, and its state at this step
        d = torch.cdist(state.pos_m.float(), state.pos_m.float())
        d = d.masked_fill(~active[:, None, :], float("inf"))
        d.diagonal(dim1=1, dim2=2).fill_(float("inf"))
        dist, j = d.min(-1)
        c.near_dist = torch.where(active, dist, c.near_dist)
        c.near_vehicle = torch.where(active, iv[j], c.near_vehicle)
        c.near_state = torch.where(active, cat.gather(1, j), c.near_state)
        cos = torch.cos(state.heading_rad - state.heading_rad.gather(1, j)).float()
        c.near_cos = torch.where(active, cos, c.near_cos)
        return action

    def flat(self, name: str) -> np.ndarray:
        """A tally over every scenario slot in use, in the order of ``run_episodes``' outcomes."""
        return np.concatenate([getattr(c, name)[c.present].numpy() for c in self.chunks])


def main():
    parser = checkpoint_parser(__doc__)
    parser.add_argument("--json", help="also write the summary to this file")
    parser.add_argument(
        "--eager",
        action="store_true",
        help="run EagerUnderMask (with the checkpoint's sim config) instead of its policy",
    )
    parser.add_argument(
        "--plot", help="draw the agents on the road at the limit, in the scenario with most held, to this PNG"
    )
    opt = parser.parse_args()
    pol = load_policy(opt.folder)
    if opt.eager:
        pol = EagerUnderMask(pol.cfg)
    probe = Probe(pol)
    res = run_and_report(opt, probe, pol.cfg, detail=f"{pol.variant}: ")
    if pol.variant not in ("am", "am-eager"):
        print(f"  ({pol.variant} is not AM-MAPPO: 'held' says what AM-MAPPO's mask would forbid in its states)")
    top = {"vehicles": pol.cfg.vehicle.speed_max_mps, "robots": pol.cfg.robot.speed_max_mps}
    out = summarize(probe, res.outcomes, pol.cfg.dt_s, top)
    print_summary(out)
    if opt.plot:
        label = f"{pol.variant} {Path(opt.folder).name}"
        episode = plot_standstill(probe, res.outcomes, opt.plot, label, opt.seed0)
        print(f"  {opt.plot}: scenario seed {opt.seed0 + episode}")
    if opt.json:
        import json

        out = {"folder": opt.folder, "variant": pol.variant, "episodes": opt.episodes, "seed0": opt.seed0, **out}
        with open(opt.json, "w") as f:
            json.dump(out, f, indent=1)


def shares(values: np.ndarray) -> dict[str, float]:
    """Percent of ``values`` (indices into ``STATES``) in each state."""
    n = max(len(values), 1)
    return {s: 100.0 * float((values == k).sum()) / n for k, s in enumerate(STATES)}


def summarize(probe: Probe, o, dt_s: float, speed_max_mps: dict[str, float]) -> dict:
    """Per class: the share of active steps in each state for agents that finish and for those that time out;
    for the latter, the state of their last step; and, for those held then, how long they had been held and
    who stood nearest; and the mean speed over the active steps, in percent of the class's top speed
    (``speed_max_mps``, by class name). ``against_mask_steps`` counts the steps where the policy picked a
    positive acceleration the mask forbids (none for AM-MAPPO, which obeys it)."""
    counts, last = probe.flat("counts"), probe.flat("last")
    if len(last) != len(o.spawned):
        raise ValueError(f"the probe saw {len(last)} agents, the outcomes hold {len(o.spawned)}")
    near_dist, near_vehicle, near_state = probe.flat("near_dist"), probe.flat("near_vehicle"), probe.flat("near_state")
    near_cos, held_s = probe.flat("near_cos"), probe.flat("held_run") * dt_s
    against, speed_sum = probe.flat("against_mask"), probe.flat("speed_sum")
    out_at_limit = timed_out(o)
    out = {}
    for name, cls in (("vehicles", o.is_vehicle), ("robots", ~o.is_vehicle)):
        c = {}
        for outcome, sel in (("finished", o.finished & cls), ("timed_out", out_at_limit & cls)):
            steps = counts[sel].sum(0)
            total = max(int(steps.sum()), 1)
            c[outcome] = {
                "agents": int(sel.sum()),
                **{s: 100.0 * int(k) / total for s, k in zip(STATES, steps, strict=True)},
                "speed_pct_of_max": 100.0 * float(speed_sum[sel].sum()) / total / speed_max_mps[name],
            }
        sel = out_at_limit & cls
        c["against_mask_steps"] = int(against[cls].sum())
        c["at_limit"] = shares(last[sel])
        held = sel & (last == HELD)
        c["held_at_limit"] = int(held.sum())
        if held.any():
            other = near_vehicle[held] != o.is_vehicle[held]
            mutual = near_state[held] == HELD
            cos = near_cos[held]
            c["held_for_s_p10_p50_p90"] = np.quantile(held_s[held], [0.1, 0.5, 0.9]).tolist()
            c["nearest"] = {
                "other_class": 100.0 * float(other.mean()),
                "itself_held": 100.0 * float(mutual.mean()),
                "distance_m_p10_p50_p90": np.nanquantile(near_dist[held], [0.1, 0.5, 0.9]).tolist(),
                "same_heading": 100.0 * float((cos > 0.866).mean()),
                "opposite_heading": 100.0 * float((cos < -0.866).mean()),
                "across": 100.0 * float((np.abs(cos) <= 0.866).mean()),
            }
        out[name] = c
    return out


STATE_COLOURS = {"moving": "tab:green", "held": "tab:red", "waits": "tab:orange", "starts": "tab:blue"}


def plot_standstill(probe: Probe, o, path: str, label: str, seed0: int) -> int:
    """Draws the agents still on the road at the limit, coloured by the state of their last step, in the
    scenario where most of them are held; returns that scenario's index."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch, Polygon

    from sim.map import arterial_map
    from sim.render import _box, draw_map

    last, pose, half = probe.flat("last"), probe.flat("pose"), probe.flat("half")
    on_road = timed_out(o)
    held = on_road & (last == HELD)
    if not on_road.any():
        raise ValueError("no agent is on the road at the limit; nothing to draw")
    counts = np.bincount(o.episode[held if held.any() else on_road], minlength=int(o.episode.max()) + 1)
    episode = int(counts.argmax())
    fig, ax = plt.subplots(figsize=(11, 5))
    draw_map(ax, arterial_map(), conflicts=True, xlim=(-30, 30))
    for k in np.flatnonzero(on_road & (o.episode == episode)):
        colour = STATE_COLOURS[STATES[last[k]]]
        ax.add_patch(Polygon(_box(*pose[k], *half[k]), closed=True, fc=colour, ec="k", lw=0.6, zorder=6))
    n_held, n_on = int((held & (o.episode == episode)).sum()), int((on_road & (o.episode == episode)).sum())
    ax.set_title(
        f"{label}, scenario seed {seed0 + episode}: the {n_on} agents on the road at the limit, {n_held} held",
        fontsize=9,
    )
    handles = [Patch(fc=c, ec="k", label=s) for s, c in STATE_COLOURS.items()]
    ax.legend(handles=handles + ax.get_legend_handles_labels()[0], loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return episode


def print_summary(out: dict) -> None:
    def pct(d):
        return ", ".join(f"{s} {d[s]:.1f}%" for s in STATES)

    for name, c in out.items():
        for outcome in ("finished", "timed_out"):
            print(
                f"  {name} {outcome.replace('_', ' ')} ({c[outcome]['agents']}): active steps {pct(c[outcome])}; "
                f"mean speed {c[outcome]['speed_pct_of_max']:.1f}% of the top"
            )
        if c["against_mask_steps"]:
            print(f"    {c['against_mask_steps']} steps with a positive acceleration the mask forbids")
        if not c["timed_out"]["agents"]:
            continue
        print(f"    at the limit: {pct(c['at_limit'])}")
        if not c["held_at_limit"]:
            continue
        h, nb = c["held_for_s_p10_p50_p90"], c["nearest"]
        q = nb["distance_m_p10_p50_p90"]
        print(
            f"    held at the limit ({c['held_at_limit']}), without a break for 10/50/90% "
            f"{h[0]:.1f} / {h[1]:.1f} / {h[2]:.1f} s"
        )
        print(
            f"    nearest agent: of the other class {nb['other_class']:.1f}%, itself held {nb['itself_held']:.1f}%, "
            f"centre 10/50/90% {q[0]:.1f} / {q[1]:.1f} / {q[2]:.1f} m away; heading the same "
            f"{nb['same_heading']:.1f}%, opposite {nb['opposite_heading']:.1f}%, across {nb['across']:.1f}%"
        )


if __name__ == "__main__":
    main()
