"""The ``dmps-verify`` command line: a thin shell over library functions.

Exit codes: 0 success, 2 invalid input (a malformed scenario or argument; nothing is written).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table

from dmps_verify.checkpoint import CheckpointError
from sim.scenario import DENSITIES, ScenarioError

console = Console()


class UsageError(Exception):
    """Invalid settings given on the command line (exit code 2)."""


err_console = Console(stderr=True)


def _rate_cell(m: dict) -> str:
    if "ci95" in m:
        lo, hi = m["ci95"]
        return f"{m['value']:.1f}%  ({m['count']}/{m['of']}, 95% CI {lo:.1f}-{hi:.1f})"
    return f"{m['value']:.3f}  (n = {m['of']})"


def metrics_table(metrics: dict, title: str) -> Table:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value")
    for key, m in metrics.items():
        if isinstance(m, dict) and "value" in m:
            table.add_row(key, _rate_cell(m))
    for term, v in metrics.get("reward_terms_per_agent", {}).items():
        table.add_row(f"reward: {term} (per agent)", f"{v:+.3f}")
    return table


def cmd_simulate(args) -> int:
    from rich.progress import Progress

    from dmps_verify.simulate import make_controller, run_episodes, scenarios_for, write_metrics
    from sim.config import SimConfig
    from sim.map import arterial_map
    from sim.render import render_episode

    cfg = SimConfig(lidar_beams=args.lidar_beams)
    scenarios = scenarios_for(args.scenario, args.episodes, args.seed)
    try:
        controller = make_controller(args.controller, cfg, args.checkpoint or None)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if hasattr(controller, "cfg"):  # a trained policy brings the config it was trained with
        cfg = controller.cfg
    if args.shield == "cbf":
        from controllers.shield import CBFShield

        controller = CBFShield(controller, cfg)
    record = [0] if args.render else []
    with Progress(console=err_console, transient=True) as bar:
        task = bar.add_task("episodes", total=len(scenarios))
        result = run_episodes(
            scenarios,
            controller,
            cfg,
            batch_size=args.batch_size,
            record=record,
            progress=lambda done: bar.update(task, completed=done),
        )
    out = Path(args.out)
    shield = getattr(controller, "stats", None)
    if shield is not None:
        result.metrics["shield"] = shield.as_dict()
    path = write_metrics(result.metrics, out)
    console.print(metrics_table(result.metrics, f"{args.controller} on {args.scenario}, {args.episodes} episodes"))
    console.print(f"wrote {path}")
    if args.render:
        tr = result.traces[0]
        target = out / f"episode0.{args.render}"
        render_episode(arterial_map(), tr.poses, tr.status, tr.is_vehicle, tr.half, target, cfg.dt_s)
        console.print(f"wrote {target}")
    return 0


def cmd_scenario(args) -> int:
    from sim.scenario import generate

    scen = generate(args.density, args.seed)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    scen.save(args.out)
    console.print(f"wrote {args.out}: {len(scen.vehicles)} vehicles, {len(scen.robots)} robots (seed {args.seed})")
    return 0


def cmd_layout(args) -> int:
    from sim.map import arterial_map
    from sim.render import plot_layout

    world = arterial_map()
    path = plot_layout(world, args.out)
    pts = world.conflict_points()
    n_vr = sum(p.kind == "vehicle-robot" for p in pts)
    console.print(f"wrote {path}: {n_vr} vehicle-robot and {len(pts) - n_vr} robot-robot conflict points")
    return 0


def cmd_bench(args) -> int:
    if args.target == "dmps":
        return _bench_dmps(args)
    if args.target == "safety":
        return _bench_safety(args)
    from dmps_verify.bench import bench_sim

    sizes = tuple(int(x) for x in args.batch_sizes.split(","))
    say = (lambda msg: None) if args.json else (lambda msg: err_console.print(f"[dim]{msg}[/dim]"))
    res = bench_sim(
        sizes, steps=args.steps, repeats=args.repeats, compile=not args.no_compile, peer=not args.no_peer, progress=say
    )
    if args.json:
        print(json.dumps(res))
        return 0
    table = Table(title="bench sim: agent-steps/s (median of repeats), dense traffic")
    for col in ("B", "LiDAR", "ours", "VMAS", "ours / VMAS", "active share"):
        table.add_column(col)
    for key, ours in res["agent_steps_per_s"].items():
        b, lid = key.split("_")
        peer = res["vmas_agent_steps_per_s"].get(key)
        table.add_row(
            b[1:],
            "32 beams" if lid == "lidar" else "off",
            f"{ours:,.0f}",
            "-" if peer is None else f"{peer:,.0f}",
            "-" if not peer else f"{ours / peer:.2f}",
            f"{res['active_slot_share'][key]:.2f}",
        )
    console.print(table)
    if res["ratio_b256_lidar"] is not None:
        console.print(f"ratio at B = 256 with LiDAR: {res['ratio_b256_lidar']:.2f}")
    return 0


def _train_overrides(pairs: list[str]) -> dict:
    """``--set name=value`` pairs, typed by the TrainArgs field they name."""
    import dataclasses

    from dmps_verify.train import TrainArgs

    types = {f.name: f.type for f in dataclasses.fields(TrainArgs)}
    out = {}
    for pair in pairs:
        name, sep, raw = pair.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in types:
            raise UsageError(f"--set {pair!r}: expected NAME=VALUE with NAME one of {', '.join(types)}")
        kind = types[name] if isinstance(types[name], str) else types[name].__name__
        try:
            if kind == "bool":
                if raw.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(raw)
                out[name] = raw.lower() in ("true", "1")
            else:
                out[name] = {"int": int, "float": float, "str": str}[kind](raw)
        except ValueError:
            raise UsageError(f"--set {pair!r}: {name} takes a {kind}") from None
    return out


def cmd_train(args) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from dmps_verify.train import TrainArgs, train

    try:
        targs = TrainArgs(
            variant=args.variant,
            steps=args.steps,
            seed=args.seed,
            out=args.out,
            num_envs=args.num_envs,
            rollout_len=args.rollout_len,
            density=args.density,
            compile=args.compile,
            dmps_latent=args.dmps_latent,
            checkpoint_every=args.checkpoint_every,
            **_train_overrides(args.set),
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>5.1f}%"),
        TextColumn("{task.fields[stats]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=err_console) as bar:
        task = bar.add_task(f"train {args.variant} s{args.seed}", total=args.steps, stats="")

        def show(row):
            stats = (
                f"reward/step {row['step_reward']:+.3f}  collision {row['collision_rate']:.1f}%"
                f"  success {row['success_rate']:.1f}%"
            )
            bar.update(task, completed=min(row["agent_steps"], args.steps), stats=stats)

        tr = train(targs, resume=args.resume, progress=show)
    console.print(
        f"trained {args.variant} seed {args.seed}: {tr.agent_steps:,} agent-steps, {tr.iteration} iterations, "
        f"{tr.wall_s:.0f} s; checkpoint {Path(args.out) / 'final.safetensors'}"
    )
    return 0


def _bench_dmps(args) -> int:
    from dmps_verify.bench import bench_dmps

    res = bench_dmps(shipped_latent=args.shipped_latent, shipped_hidden=args.shipped_latent)
    if args.json:
        print(json.dumps(res))
        return 0
    table = Table(title="bench dmps: one correction for a dense scene (25 agents), H = 10")
    for col in ("size", "gradient", "p50 ms", "p90 ms", "p99 ms", "batched agent-steps/s (B = 256)"):
        table.add_column(col)
    for key, rec in res.items():
        if key == "settings":
            continue
        size = f"latent {rec['latent_dim']}, hidden {rec['hidden_dim']}"
        method = "autograd" if key.endswith("_autograd") else "forward-mode"
        table.add_row(
            size,
            method,
            f"{rec['p50_ms']:.2f}",
            f"{rec['p90_ms']:.2f}",
            f"{rec['p99_ms']:.2f}",
            f"{rec['batched_agent_steps_per_s']:,.0f}",
        )
    console.print(table)
    return 0


SAFETY_TARGETS_MS = {"cbf_osqp": 0.1, "nmpc_h10_warm": 20.0}
"""Issue 4's p50 targets, ms."""


def _bench_safety(args) -> int:
    from dmps_verify.bench import bench_safety

    say = (lambda msg: None) if args.json else (lambda msg: err_console.print(f"[dim]{msg}[/dim]"))
    res = bench_safety(n_scenes=args.scenes, steps=args.steps, nmpc_agents=args.nmpc_agents, progress=say)
    if args.json:
        print(json.dumps(res))
        return 0
    table = Table(title="bench safety: latency per decision, ms (one agent unless named)")
    for col in ("layer", "n", "p50", "p90", "p99", "target p50"):
        table.add_column(col)
    for key, rec in res.items():
        if key == "settings":
            continue
        target = SAFETY_TARGETS_MS.get(key)
        mark = "" if target is None else f"<= {target:g} ({'met' if rec['p50_ms'] <= target else 'NOT met'})"
        table.add_row(key, str(rec["n"]), f"{rec['p50_ms']:.3f}", f"{rec['p90_ms']:.3f}", f"{rec['p99_ms']:.3f}", mark)
    console.print(table)
    console.print(json.dumps(res["settings"], indent=1))
    return 0


def cmd_evaluate(args) -> int:
    from controllers.variants import VARIANTS
    from dmps_verify.evaluate import evaluate, write_plots, write_tables
    from dmps_verify.policies import MODELS_DIR

    variants = [v.strip() for v in args.variants.split(",")] if args.variants else list(VARIANTS)
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise UsageError(f"--variants: unknown {unknown[0]!r} (known: {', '.join(VARIANTS)})")
    root = Path(args.models) if args.models else MODELS_DIR
    try:
        results = evaluate(
            variants, args.episodes, args.scenario, root, progress=lambda m: err_console.print(f"[dim]{m}[/dim]")
        )
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.out)
    written = write_tables(results, out) + write_plots(results, out)
    for path in written:
        if path.suffix == ".md":
            console.print(path.read_text())
    console.print("wrote " + ", ".join(str(p) for p in written))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dmps-verify", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="run episodes and write metrics.json")
    s.add_argument("--scenario", default="dense", help=f"a density ({', '.join(DENSITIES)}) or a scenario JSON file")
    s.add_argument("--episodes", type=int, default=20)
    s.add_argument(
        "--controller",
        default="scripted",
        help="scripted, zero, cbf (scripted + CBF-QP), policy, or a variant name (dmps, ...)",
    )
    s.add_argument("--checkpoint", default="", help="with --controller policy: a training output folder")
    s.add_argument("--shield", default="none", choices=("none", "cbf"), help="pass every action through the CBF-QP")
    s.add_argument("--seed", type=int, default=0, help="seed of the first generated scenario")
    s.add_argument("--out", default="runs/simulate")
    s.add_argument("--batch-size", type=int, default=64, help="episodes simulated at once")
    s.add_argument("--lidar-beams", type=int, default=32)
    s.add_argument("--render", choices=("gif", "png"), help="render episode 0")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("train", help="train a MAPPO variant (checkpoints, --resume)")
    s.add_argument("--variant", default="dmps", help="vanilla, rs, am, dmps, dmps-no-pred, dmps-no-grad")
    s.add_argument("--steps", type=int, default=50_000_000, help="agent-steps budget")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default="runs/train")
    s.add_argument("--num-envs", type=int, default=64)
    s.add_argument("--rollout-len", type=int, default=64)
    s.add_argument("--density", default="dense", choices=tuple(DENSITIES))
    s.add_argument("--dmps-latent", type=int, default=64)
    s.add_argument("--checkpoint-every", type=int, default=10, help="iterations between checkpoints")
    s.add_argument("--compile", action="store_true", help="compile the simulator kernels")
    s.add_argument("--resume", action="store_true", help="continue from OUT/latest if present")
    s.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="any other TrainArgs field, e.g. --set epochs=4 --set minibatches=8 (repeatable)",
    )
    s.set_defaults(func=cmd_train)

    s = sub.add_parser("evaluate", help="evaluate the shipped models: Tables I and II and the plots")
    s.add_argument("--scenario", default="dense", choices=tuple(DENSITIES))
    s.add_argument("--episodes", type=int, default=200, help="evaluation episodes per training seed")
    s.add_argument("--variants", default="", help="comma-separated; default all")
    s.add_argument("--models", default="", help="folder of <variant>/seed<k>/ checkpoints; default the shipped ones")
    s.add_argument("--out", default="docs/results")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("scenario", help="write a generated scenario file to start from")
    s.add_argument("--density", default="dense", choices=tuple(DENSITIES))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_scenario)

    s = sub.add_parser("layout", help="plot the map with its conflict points")
    s.add_argument("--out", default="docs/layout.png")
    s.set_defaults(func=cmd_layout)

    s = sub.add_parser("bench", help="benchmarks (sim, dmps, safety)")
    s.add_argument("target", choices=("sim", "dmps", "safety"))
    s.add_argument("--scenes", type=int, default=2, help="bench safety: dense scenes")
    s.add_argument("--nmpc-agents", type=int, default=8, help="bench safety: agents the NMPC is timed on")
    s.add_argument("--shipped-latent", type=int, default=64, help="bench dmps: the shipped latent (and hidden) size")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--batch-sizes", default="1,64,256")
    s.add_argument("--steps", type=int, default=20, help="timed steps (bench safety: consecutive states)")
    s.add_argument("--repeats", type=int, default=3)
    s.add_argument("--no-compile", action="store_true", help="eager PyTorch only")
    s.add_argument("--no-peer", action="store_true", help="skip VMAS")
    s.set_defaults(func=cmd_bench)
    return p


def _check_args(args) -> None:
    for name in ("episodes", "batch_size", "steps", "repeats", "num_envs", "rollout_len", "checkpoint_every"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            raise ScenarioError(f"--{name.replace('_', '-')}", f"must be >= 1, got {v}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        _check_args(args)
        return args.func(args)
    except (ScenarioError, UsageError, CheckpointError) as exc:
        err_console.print(f"error: {exc}", highlight=False, soft_wrap=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
