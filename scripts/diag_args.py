"""The command line the checkpoint diagnostics in scripts/ share: CHECKPOINT_DIR DENSITY EPISODES [--seed0 S]."""

import argparse

from sim.scenario import DENSITIES

VALIDATION_SEED0 = 20_000_000
"""First scenario seed of the validation set (the evaluation set of ``dmps-verify evaluate`` starts at
10,000,000), so that choosing a training setting does not look at the evaluation set."""


def checkpoint_parser(doc: str) -> argparse.ArgumentParser:
    """A parser with the shared positional arguments and ``--seed0``; callers may add their own."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("folder")
    parser.add_argument("density", choices=sorted(DENSITIES))
    parser.add_argument("episodes", type=int)
    parser.add_argument("--seed0", type=int, default=VALIDATION_SEED0)
    return parser


def run_and_report(opt: argparse.Namespace, controller, cfg, detail: str = ""):
    """Runs ``opt.episodes`` scenarios of ``opt.density`` from ``opt.seed0`` under ``controller`` and
    prints the shared header line (folder, scenarios, ``detail``, collisions and success); returns the
    ``run_episodes`` result."""
    import torch

    from dmps_verify.simulate import run_episodes, scenarios_for

    with torch.no_grad():
        res = run_episodes(scenarios_for(opt.density, opt.episodes, opt.seed0), controller, cfg)
    m = res.metrics
    print(
        f"{opt.folder} {opt.density} ({opt.episodes} episodes from seed {opt.seed0}): {detail}"
        f"collisions {m['collision_rate']['value']:.1f}%, success {m['success_rate']['value']:.1f}%"
    )
    return res


def override_alpha(policy, alpha: float | None) -> None:
    """Sets a DMPS policy's correction step size (``--alpha``); None leaves the trained one."""
    import dataclasses

    if alpha is not None:
        policy.agents.dmps.cfg = dataclasses.replace(policy.agents.dmps.cfg, alpha=alpha)


def timed_out(o):
    """Agents of ``AgentOutcomes`` (or anything with its boolean fields) still on the road at the limit: spawned,
    and neither finished, collided nor off the road."""
    return o.spawned & ~o.finished & ~o.collided & ~o.offroad


def report_by_class(label: str, res) -> None:
    """Prints ``label``, the collision rates by pair (vr / vv / rr), success and delay of a ``run_episodes``
    result, then each class's shares that finish, collide, time out and leave the road."""
    o, m = res.outcomes, res.metrics
    rate = {k: m[f"{k}_collision_rate"]["value"] for k in ("vr", "vv", "rr")}
    print(
        f"{label}: collisions {m['collision_rate']['value']:.1f}% "
        f"(vr {rate['vr']:.1f} vv {rate['vv']:.1f} rr {rate['rr']:.1f}), success {m['success_rate']['value']:.1f}%, "
        f"delay {m['avg_delay_s']['value']:.2f} s"
    )
    for name, mask in (("vehicles", o.is_vehicle & o.spawned), ("robots", ~o.is_vehicle & o.spawned)):
        total = max(int(mask.sum()), 1)
        share = {
            "finish": (o.finished & mask).sum(),
            "collide": (o.collided & mask).sum(),
            "time out": (mask & timed_out(o)).sum(),
            "off road": (o.offroad & mask).sum(),
        }
        parts = ", ".join(f"{k} {100 * v / total:.1f}%" for k, v in share.items())
        print(f"  {name} ({int(mask.sum())} spawned): {parts}")
