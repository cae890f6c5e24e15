"""The ``dmps-verify`` command line: a thin shell over library functions.

Exit codes: 0 success, 2 invalid input (a malformed scenario or argument; nothing is written).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path

from rich.console import Console
from rich.table import Table

from dmps_verify.checkpoint import CheckpointError
from sim.scenario import DENSITIES, ScenarioError

console = Console()


class UsageError(Exception):
    """Invalid settings given on the command line (exit code 2)."""


err_console = Console(stderr=True)
PROGRESS_LINE_S = 60.0
"""``dmps-verify train`` without a terminal: seconds of training between two plain progress lines."""
NMPC_SOLVERS = ("ipopt", "fatrop", "ipopt+fatrop")
"""``controllers.nmpc.SOLVERS``, named here so that building the parser does not import CasADi."""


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


def _bench_progress(args) -> Callable[[str], None]:
    """A bench's progress lines, dimmed on stderr; none under ``--json``."""
    return (lambda msg: None) if args.json else (lambda msg: err_console.print(f"[dim]{msg}[/dim]"))


def _printed_json(args, res: dict) -> bool:
    """Under ``--json``: prints ``res`` as one JSON object on stdout, and says whether it did."""
    if args.json:
        print(json.dumps(res))
    return bool(args.json)


def cmd_bench(args) -> int:
    if args.target == "train":
        return _bench_train(args)
    if args.target == "dmps":
        return _bench_dmps(args)
    if args.target == "safety":
        return _bench_safety(args)
    if args.target == "falsify":
        from dmps_verify.falsify import bench_falsify

        say = _bench_progress(args)
        try:
            res = bench_falsify(
                episodes=args.falsify_episodes, repeats=args.repeats, progress=say, ray_workers=args.ray_workers
            )
        except RuntimeError as exc:  # Ray missing, or its workers on another torch
            err_console.print(f"error: {exc}", highlight=False, soft_wrap=True)
            return 2
        if _printed_json(args, res):
            return 0
        console.print(
            f"bench falsify ({res['episodes']} dense episodes, {res['torch_threads']} threads, median of "
            f"{res['repeats']}): rollout {res['rollout_s_per_episode']:.3f} s, FCL confirmation "
            f"{res['confirm_s_per_episode']:.3f} s an episode ({100 * res['confirm_share']:.0f}%); "
            f"{res['episodes_per_s']:.2f} episodes/s"
        )
        if "ray" in res:
            r = res["ray"]
            console.print(
                f"  on {r['workers']} Ray actors x {r['threads']} thread(s): {r['s_per_episode']:.3f} s an episode "
                f"({r['episodes_per_s']:.2f} episodes/s), {r['speedup']:.2f}x the local backend (median of repeats)"
            )
        return 0
    from dmps_verify.bench import bench_sim

    sizes = tuple(int(x) for x in args.batch_sizes.split(","))
    say = _bench_progress(args)
    res = bench_sim(
        sizes, steps=args.steps, repeats=args.repeats, compile=not args.no_compile, peer=not args.no_peer, progress=say
    )
    if _printed_json(args, res):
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
        optional = kind.endswith(" | None")
        kind = kind.removesuffix(" | None")
        try:
            if optional and raw.lower() == "none":
                out[name] = None
            elif kind == "bool":
                if raw.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(raw)
                out[name] = raw.lower() in ("true", "1")
            else:
                out[name] = {"int": int, "float": float, "str": str}[kind](raw)
        except ValueError:
            raise UsageError(f"--set {pair!r}: {name} takes a {kind}") from None
    return out


def episode_figures(row: dict, last: dict | None) -> str:
    """The training figures of a progress line: those of ``row`` when its iteration ended episodes, else
    those of ``last``, the latest iteration that did, with its number. Episodes last several rollouts and
    the scenes start together, so many iterations end none and their rates are NaN."""
    if last is None:
        return "no episode ended yet"
    text = (
        f"collision {last['collision_rate']:.1f}%  success {last['success_rate']:.1f}%"
        f" (vehicles {last['v/success_rate']:.1f}%, robots {last['r/success_rate']:.1f}%)"
    )
    return text if last is row else f"{text} at it {last['iteration']}"


def cmd_train(args) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from dmps_verify.train import ResumeMismatch, TrainArgs, train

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
    # A live bar needs a terminal; a run in the background (nohup, a log file) gets a plain line instead,
    # on its first iteration and then at most every PROGRESS_LINE_S seconds of training.
    plain = not err_console.is_terminal
    last_line = [-math.inf]
    last_episodes = [None]
    with Progress(*columns, console=err_console, disable=plain) as bar:
        task = bar.add_task(f"train {args.variant} s{args.seed}", total=args.steps, stats="")

        def show(row):
            if math.isfinite(row["collision_rate"]):
                last_episodes[0] = row
            episodes = episode_figures(row, last_episodes[0])
            stats = f"reward/step {row['step_reward']:+.3f}  {episodes}"
            bar.update(task, completed=min(row["agent_steps"], args.steps), stats=stats)
            if plain and row["wall_s"] - last_line[0] >= PROGRESS_LINE_S:
                last_line[0] = row["wall_s"]
                print(
                    f"train {args.variant} s{args.seed}: it {row['iteration']}  {row['agent_steps']:,} /"
                    f" {args.steps:,} agent-steps ({100 * row['agent_steps'] / args.steps:.1f}%)"
                    f"  {row['wall_s'] / 60:.1f} min  {row['density']}  {stats}",
                    file=sys.stderr,
                    flush=True,
                )

        try:
            tr = train(targs, resume=args.resume, progress=show)
        except ResumeMismatch as exc:
            raise UsageError(str(exc)) from None
    console.print(
        f"trained {args.variant} seed {args.seed}: {tr.agent_steps:,} agent-steps, {tr.iteration} iterations, "
        f"{tr.wall_s:.0f} s; checkpoint {Path(args.out) / 'final.safetensors'}",
        soft_wrap=True,
    )
    return 0


def _bench_dmps(args) -> int:
    from dmps_verify.bench import bench_dmps, shipped_dmps_size

    shipped = None
    if args.shipped_latent is not None or args.shipped_horizon is not None:
        latent, hidden, horizon = shipped_dmps_size()
        if args.shipped_latent is not None:
            latent = hidden = args.shipped_latent
        horizon = horizon if args.shipped_horizon is None else args.shipped_horizon
        shipped = (latent, hidden, horizon)
    res = bench_dmps(shipped, batched_calls=args.batched_calls)
    if _printed_json(args, res):
        return 0
    table = Table(title="bench dmps: one correction for a dense scene (25 agents)")
    for col in ("size", "gradient", "p50 ms", "p90 ms", "p99 ms", "batched agent-steps/s (B = 256)"):
        table.add_column(col)
    for key, rec in res.items():
        if key == "settings":
            continue
        size = f"latent {rec['latent_dim']}, hidden {rec['hidden_dim']}, H {rec['horizon']}"
        table.add_row(
            size,
            rec["method"] + (" (default)" if rec["method"] == "adjoint" else ""),
            f"{rec['p50_ms']:.2f}",
            f"{rec['p90_ms']:.2f}",
            f"{rec['p99_ms']:.2f}",
            f"{rec['batched_agent_steps_per_s']:,.0f}",
        )
    console.print(table)
    return 0


SAFETY_TARGETS_MS = {"cbf_osqp": 0.1, "nmpc_h10_warm": 20.0}
"""Issue 4's p50 targets, ms."""


@contextlib.contextmanager
def _c_stdout_to_stderr():
    """Sends what native libraries write to file descriptor 1 (HiGHS prints a banner) to stderr,
    so that ``--json`` output stays one parseable object."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _bench_safety(args) -> int:
    from controllers.nmpc import SOLVERS
    from dmps_verify.bench import bench_safety

    solvers = tuple(x.strip() for x in args.nmpc_solver.split(",") if x.strip())
    valid = all(x in SOLVERS and "+" not in x for x in solvers) and len(set(solvers)) == len(solvers)
    if not (valid and solvers and solvers[0] == "ipopt"):
        others = ", ".join(x for x in SOLVERS[1:] if "+" not in x)
        err_console.print(f"[red]--nmpc-solver takes ipopt first, then any of {others}[/red]")
        return 2
    say = _bench_progress(args)
    with _c_stdout_to_stderr():
        res = bench_safety(
            n_scenes=args.scenes,
            steps=args.steps,
            nmpc_agents=args.nmpc_agents,
            progress=say,
            nmpc_solvers=solvers,
        )
    if _printed_json(args, res):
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


TRAIN_TARGET_MIN = 45.0
"""Issue 3: training a variant to its shipped quality takes at most 45 minutes on the 2-core machine."""


def _bench_train(args) -> int:
    from controllers.variants import VARIANTS
    from dmps_verify.bench import bench_train

    variants = list(VARIANTS) if args.variants == "all" else [v.strip() for v in args.variants.split(",")]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        err_console.print(f"[red]unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)}[/red]")
        return 2
    say = _bench_progress(args)
    res = bench_train(variants, iterations=args.iterations, warmup=args.warmup, progress=say)
    if _printed_json(args, res):
        return 0
    table = Table(
        title=f"bench train: each shipped recipe's training iterations (medians); target <= {TRAIN_TARGET_MIN:g} min"
    )
    for col in ("variant", "density", "s/iter", "steps/s", "as trained", "minutes", "as trained"):
        table.add_column(col)
    for v in variants:
        rec = res[v]
        proj, mins = rec["projected_min"], rec["as_trained_projected_min"]
        mark = f"{proj:.1f} {'met' if proj <= TRAIN_TARGET_MIN else 'NOT met'}"
        for i, (density, _) in enumerate(rec["stages"]):
            trained = rec["as_trained_agent_steps_per_s"].get(density)
            last = i == len(rec["stages"]) - 1
            table.add_row(
                v if i == 0 else "",
                density,
                f"{rec['iteration_s'][density]:.2f}",
                f"{rec['agent_steps_per_s'][density]:,.0f}",
                "-" if trained is None else f"{trained:,.0f}",
                mark if last else "",
                ("-" if mins is None else f"{mins:.1f}") if last else "",
            )
    console.print(table)
    console.print(
        "steps/s: agent-steps per second of training iterations here; as trained: the same from the shipped seed's "
        "own log. minutes: the recipe's whole budget at these rates."
    )
    console.print(json.dumps(res["settings"], indent=1))
    return 0


def cmd_shield_check(args) -> int:
    from rich.progress import Progress

    from dmps_verify.shield_check import shield_report

    with Progress(console=err_console, transient=True) as bar:
        task = bar.add_task("closed-loop cases", total=args.cases)
        res = shield_report(
            args.cases,
            args.steps,
            args.seed,
            progress=lambda n: bar.update(task, completed=n),
            swept_bound=not args.no_swept_bound,
            nmpc_solver=args.nmpc_solver,
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "shield_check.json").write_text(json.dumps(res, indent=1) + "\n")
    table = Table(title=f"closed-loop shield check: {res['cases']} cases with a feasible start, {res['steps']} steps")
    for col in ("shield", "overlap (discrete FCL)", "95% CI", "swept contact (FCL CCD or sampled)", "of which sampled"):
        table.add_column(col)
    for name in ("mpc", "cbf"):
        o, w = res[f"{name}_overlap"], res[f"{name}_swept_contact_cases"]
        ws = res[f"{name}_swept_sampled_cases"]
        table.add_row(
            name,
            f"{o['count']}/{o['of']} ({o['percent']:.1f}%)",
            f"[{o['ci95'][0]:.1f}, {o['ci95'][1]:.1f}]",
            f"{w['count']}/{w['of']}",
            f"{ws['count']}/{ws['of']}",
        )
    console.print(table)
    console.print(f"wrote {out / 'shield_check.json'}")
    return 0


def _load_compare_policy(checkpoint_dir: str | None):
    from dmps_verify.policies import default_policy, load_policy

    if not checkpoint_dir:
        return default_policy()
    name = "final" if (Path(checkpoint_dir) / "final.json").exists() else "latest"
    return load_policy(checkpoint_dir, name)


def _saved_counterexample_trace(path: str, scenario: str, scen, policy) -> tuple:
    """``--recording``: the confirmed trace of the counterexample file ``scenario``, read from a recording saved
    by ``scripts/save_recording.py`` (``dmps_verify.recordings``) instead of replayed, and its layout record.
    Refused unless the file is a counterexample, the policy is the controller its campaign ran, and the
    recording's trace is the one FCL confirmed (equal digests)."""
    from dmps_verify.falsify import policy_identity
    from dmps_verify.recordings import RecordingError, load_recording
    from falsification.campaign import counterexample_notes

    notes = counterexample_notes(scen)
    if notes is None:
        raise UsageError(f"--recording stands in for a counterexample's replay; {scenario} is not a counterexample")
    ran, loaded = notes.get("campaign", {}).get("controller", ""), policy_identity(policy)
    if ran and ran != loaded:
        raise UsageError(f"{scenario} was found under {ran}, not the policy loaded ({loaded})")
    file = Path(path)
    name = file.stem if file.suffix in (".safetensors", ".json") else file.name
    try:
        rec, info = load_recording(file.parent, name, policy.cfg)
    except RecordingError as exc:
        raise UsageError(str(exc)) from None
    if info["trace_sha256"] != notes["trace_sha256"]:
        raise UsageError(f"{path}: a recording of another trace than {scenario}'s confirmed one")
    first, stop = info["steps"]
    return rec, {
        "recording": str(file.parent / name),
        "recorded_on": info.get("cpu", ""),
        "saved_steps": [first, stop - 1],
        "identical": True,
    }


def cmd_compare(args) -> int:
    from rich.progress import Progress

    from controllers.nmpc import NMPCConfig
    from controllers.variants import variant_spec
    from dmps_verify import compare as cmp
    from sim.scenario import DENSITIES, Scenario, generate

    if args.episodes and args.recording:
        raise UsageError("--recording gives one counterexample's trace; a sweep (--episodes) records its own")
    nmpc = NMPCConfig(solver=args.nmpc_solver, wide_search=args.nmpc_wide_search)
    policy = _load_compare_policy(args.checkpoint)
    if not variant_spec(policy.variant).uses_dmps_model:
        raise UsageError(f"compare needs a DMPS policy; {args.checkpoint or 'the default'} is {policy.variant!r}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.episodes:
        with Progress(console=err_console, transient=True) as bar:
            task = bar.add_task("critical states", total=args.max_states)
            density = args.scenario if args.scenario in DENSITIES else "dense"
            labels = [args.seed + e for e in range(args.episodes)]
            rows, summaries = cmp.sweep(
                [generate(density, k) for k in labels],
                labels,
                policy,
                args.max_states,
                lambda n: bar.update(task, completed=n),
                nmpc=nmpc,
            )
        summary = cmp.write_sweep(rows, out)
        summary.update(
            {
                "episodes": args.episodes,
                "critical_states_found": summaries,
                "checkpoint": str(args.checkpoint or ""),
                "nmpc_solver": nmpc.solver,
                "nmpc_wide_search": nmpc.wide_search,
            }
        )
        (out / "sweep_summary.json").write_text(json.dumps(summary, indent=1) + "\n")
        console.print_json(json.dumps(summary))
        console.print(f"wrote {out / 'sweep.csv'}, {out / 'sweep_summary.png'}, {out / 'sweep_summary.json'}")
        return 0
    if args.agent is None or args.t is None:
        raise UsageError("compare needs --agent and --t (or --episodes N for a sweep)")
    scen = generate(args.scenario, args.seed) if args.scenario in DENSITIES else Scenario.load(args.scenario)
    if args.recording:
        rec, layout = _saved_counterexample_trace(args.recording, args.scenario, scen, policy)
    else:
        rec, layout = cmp.record_counterexample(scen, policy)
    if layout is not None and not layout["identical"]:
        err_console.print(
            f"warning: {args.scenario}: recorded at its campaign's batch layout ({layout['batch_row']} of"
            f" {layout['batch_size']}, {layout['torch_threads']} threads), the trace differs from the confirmed one"
            " (another controller or machine?); the states compared are this recording's. To compare the"
            " confirmed states, pass --recording with the trace saved where the replay is identical"
            " (scripts/save_recording.py)"
        )
    step = int(round(args.t / rec.cfg.dt_s))
    if not 0 <= step < len(rec.scenes):
        raise UsageError(f"--t {args.t} is outside the episode (0 to {(len(rec.scenes) - 1) * rec.cfg.dt_s:.1f} s)")
    try:
        res = cmp.compare_state(rec, policy, step, args.agent, nmpc)
        grid = cmp.safe_set_map(rec, step, args.agent, nmpc, n=args.grid)
    except (ValueError, IndexError) as exc:  # IndexError: a step that a saved recording does not hold
        raise UsageError(str(exc)) from None
    png = cmp.plot_safe_set(grid, res, out / "safe_set.png")
    res["safe_set"] = {"grid": args.grid, "safe_share": float(grid["safe"].mean()), "png": png.name}
    res["counterexample_trace"] = layout
    (out / "compare.json").write_text(json.dumps(res, indent=1) + "\n")
    console.print_json(json.dumps({k: res[k] for k in ("actions", "safe", "divergence")}))
    console.print(f"wrote {out / 'compare.json'} and {png}")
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
            variants,
            args.episodes,
            args.scenario,
            root,
            progress=lambda m: err_console.print(f"[dim]{m}[/dim]"),
            fresh=args.fresh,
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


def falsify_table(summary: dict, sampler: str) -> Table:
    table = Table(title=f"falsification: {sampler}, {summary['simulated']} episodes")
    table.add_column("measure")
    table.add_column("value")
    hits = f"{summary['confirmed_collisions']}  (vehicle-robot {summary['confirmed_vehicle_robot']})"
    table.add_row("confirmed collisions (FCL)", hits)
    table.add_row("first confirmed at episode", str(summary["first_confirmed_at"]))
    table.add_row("verdicts", ", ".join(f"{k} {v}" for k, v in sorted(summary["verdicts"].items())))
    if summary["best"]:
        best = summary["best"]
        table.add_row("best weighted robustness", f"{best['weighted']:+.4f} (eval {best['eval_idx']})")
    for key in ("failure_probability", "vehicle_robot_failure_probability"):
        if key in summary:
            m = summary[key]
            lo, hi = m["ci95"]
            table.add_row(
                key.replace("_", " "), f"{m['value']:.4f}  ({m['count']}/{m['of']}, 95% CP {lo:.4f}-{hi:.4f})"
            )
    div = summary.get("divergence")
    if div:
        table.add_row(
            "divergence states compared",
            f"{div['states']} ({div['mpc_feasible_states']} with a safe action; "
            + ", ".join(f"{k} {v}" for k, v in sorted(div["classification"].items()))
            + ")",
        )
        if div["best"]:
            table.add_row(
                "largest divergence ||a_d - a*||", f"{div['best']['divergence']:.4f} (eval {div['best']['eval_idx']})"
            )
        med = div["median_episode_divergence"]
        table.add_row("median episode divergence", "n/a" if med is None else f"{med:.4f}")
        if "trace_identical" in div:
            m = div["trace_identical"]
            table.add_row("states found on the campaign's own trace", f"{m['episodes']}/{m['of']} episodes")
        if "unsafe_correction_probability" in div:
            m = div["unsafe_correction_probability"]
            lo, hi = m["ci95"]
            table.add_row(
                "episodes with an unsafe correction",
                f"{m['value']:.4f}  ({m['count']}/{m['of']}, 95% CP {lo:.4f}-{hi:.4f})",
            )
    table.add_row("invalid points (not simulated)", str(summary["invalid"]))
    table.add_row("rows resumed from the database", str(summary["resumed_rows"]))
    return table


def _progress_bar():
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    return Progress(*columns, console=err_console, transient=True)


def _one_campaign(config, base, choice, out: Path, label: str, backend=None):
    """Runs (or resumes) one campaign under a progress bar; writes evals.json and campaign.png."""
    from dmps_verify.falsify import campaign_plot, divergence_scorer, export_rows
    from falsification.campaign import run_campaign
    from falsification.store import CampaignError

    seen: list = []  # this run's rows (within its budget), as the campaign last reported them

    with _progress_bar() as bar:
        task = bar.add_task(label, total=config.budget)

        def progress(done, rows):
            seen[:] = rows
            hits = sum(r.verdict == "confirmed" for r in rows)
            if config.objective == "divergence":
                top = max((r.divergence for r in rows if r.divergence is not None), default=0.0)
                text = f"{label}: divergence {top:.3f}  collisions {hits}"
            else:
                best = min((r.weighted for r in rows if r.valid), default=float("inf"))
                text = f"{label}: best {best:+.3f}  collisions {hits}"
            bar.update(task, completed=done, description=text)

        scorer = None
        if config.objective == "divergence":
            nmpc_task = bar.add_task("NMPC at critical states", total=None)
            scorer = divergence_scorer(
                choice.controller,
                config.states_per_episode,
                lambda n: bar.update(nmpc_task, completed=n),
                config.nmpc_solver,
                config.nmpc_wide_search,
            )
        try:
            summary = run_campaign(config, base, choice.controller, choice.cfg, out, progress, backend, scorer)
        except CampaignError as exc:
            raise UsageError(str(exc)) from None
    rows = list(seen)
    export_rows(rows, out / "evals.json")
    if config.objective == "divergence":  # every compared state, as the sweep's table and plots
        from dmps_verify.compare import write_sweep

        states = [{"episode": r.idx, **st} for r in rows if r.valid for st in r.states]
        sweep = write_sweep(states, out / "divergence")
        (out / "divergence" / "sweep_summary.json").write_text(json.dumps(sweep, indent=1) + "\n")
    title = f"{config.sampler} on {config.scenario} (base seed {config.base_seed}), {choice.identity[:24]}"
    campaign_plot(rows, out / "campaign.png", title)
    bad = summary["verdicts"].get("unconfirmed", 0) + summary["verdicts"].get("missed", 0)
    if bad:
        err_console.print(f"warning: {out}: {bad} episodes where the simulator and FCL disagree (unconfirmed/missed)")
    return summary, rows


def cmd_falsify(args) -> int:
    from dmps_verify.falsify import base_scenario, campaign_fingerprint, choose_controller, make_backend
    from falsification.campaign import CampaignConfig

    base = base_scenario(args.scenario, args.base_seed)
    try:
        choice = choose_controller(args.controller, args.checkpoint or None)
        config = CampaignConfig(
            budget=args.budget,
            sampler=args.sampler,
            seed=args.seed,
            batch_size=args.batch_size,
            scenario=args.scenario,
            base_seed=args.base_seed,
            controller=choice.identity,
            search_speeds=args.search_speeds,
            search_routes=args.search_routes,
            code=campaign_fingerprint(),
            objective=args.objective,
            states_per_episode=args.states_per_episode,
            nmpc_solver=args.nmpc_solver,
            nmpc_wide_search=args.nmpc_wide_search,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.divergence_episodes or args.objective == "divergence":
        from controllers.variants import variant_spec

        what = "--divergence-episodes" if args.divergence_episodes else "--objective divergence"
        if args.divergence_episodes and args.repeats > 1:
            raise UsageError("--divergence-episodes runs on one campaign; leave --repeats at 1")
        if not (hasattr(choice.controller, "variant") and variant_spec(choice.controller.variant).uses_dmps_model):
            raise UsageError(f"{what} needs a DMPS policy as the controller")
    out = Path(args.out)
    try:
        backend = make_backend(
            args.backend,
            choice,
            args.controller,
            args.checkpoint or None,
            base,
            **(
                {"workers": args.workers, "threads": args.worker_threads, "address": args.ray_address or None}
                if args.backend == "ray"
                else {}
            ),
        )
    except (ValueError, RuntimeError) as exc:
        raise UsageError(str(exc)) from None
    try:
        return _falsify(args, config, base, choice, out, backend)
    finally:
        backend.close()


def _falsify(args, config, base, choice, out: Path, backend) -> int:
    import dataclasses

    from falsification.campaign import repeat_summary

    if args.repeats > 1:
        summaries = []
        for k in range(args.repeats):
            cfg_k = dataclasses.replace(config, seed=args.seed + k)
            folder = out / f"seed{cfg_k.seed}"
            summaries.append(_one_campaign(cfg_k, base, choice, folder, f"seed {cfg_k.seed}", backend)[0])
        rep = repeat_summary(summaries)
        (out / "repeats.json").write_text(json.dumps(rep, indent=2) + "\n")
        table = Table(title=f"falsification: {args.sampler}, {args.repeats} seeded runs of {args.budget} episodes")
        table.add_column("measure")
        table.add_column("value")
        for key in ("falsified_runs", "first_confirmed_mean", "first_confirmed_median", "first_vehicle_robot_median"):
            table.add_row(key.replace("_", " "), str(rep[key]))
        table.add_row("best weighted robustness, per run", ", ".join(f"{b:+.3f}" for b in rep["best_weighted"]))
        console.print(table)
        console.print(f"wrote {out / 'repeats.json'} and one campaign folder per seed")
        return 0
    summary, rows = _one_campaign(config, base, choice, out, "episodes", backend)
    console.print(falsify_table(summary, args.sampler))
    console.print(
        f"wrote {out / 'summary.json'}, {out / 'evals.json'}, {out / 'campaign.png'}, {out / 'campaign.sqlite'}"
    )
    _replay_hint(args, out, summary)
    if args.divergence_episodes:
        from dmps_verify.falsify import divergence_stage

        with _progress_bar() as bar:
            task = bar.add_task("divergence: critical states", total=args.divergence_states)
            div = divergence_stage(
                rows,
                config.space(base, choice.cfg),
                choice.controller,
                args.divergence_episodes,
                args.divergence_states,
                out / "divergence",
                lambda n: bar.update(task, completed=n),
                args.nmpc_solver,
                args.nmpc_wide_search,
            )
        console.print(
            f"divergence over {div['mpc_feasible']} MPC-feasible states of {len(div['episodes'])} episodes: "
            f"median ||a_d - a*|| {div['median_dmps_to_mpc']}, classes {div['classification']}"
        )
        console.print(f"wrote {out / 'divergence'}/sweep.csv, sweep_summary.png, sweep_summary.json")
    return 0


def _replay_hint(args, out: Path, summary: dict) -> None:
    """After a campaign: how many counterexample files it wrote, and the command that replays and draws the
    least robust of them (the best row where that is confirmed, else the first file)."""
    files = sorted((out / "counterexamples").glob("ce_*.json"))
    if not files:
        return
    best = out / "counterexamples" / f"ce_{summary.get('best', {}).get('eval_idx', -1):06d}.json"
    pick = best if best in files else files[0]
    who = "" if args.controller == "policy" else f" --controller {args.controller}"
    who += f" --checkpoint {args.checkpoint}" if args.checkpoint else ""
    console.print(
        f"{len(files)} counterexample files in {out / 'counterexamples'}; to replay {pick.name} and draw its first"
        f" contact: dmps-verify replay {pick}{who} --render png --out {out}",
        soft_wrap=True,  # one line, to copy
    )


def cmd_replay(args) -> int:
    from dmps_verify.falsify import choose_controller, replay_record, replay_report

    try:
        choice = choose_controller(args.controller, args.checkpoint or None)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    rec, conf, notes = replay_record(args.file, choice)
    result = replay_report(args.file, rec, conf, notes)
    if args.render:
        result["render"] = str(
            _render_replay(rec, conf, choice.cfg.dt_s, Path(args.out) / f"{Path(args.file).stem}.{args.render}")
        )
    console.print_json(json.dumps(result))
    return 0 if result["identical"] else 1


def _render_replay(rec, conf, dt_s: float, target: Path) -> Path:
    """Draws a replayed counterexample: its first contact's two agents outlined, the frame of that contact
    for a PNG; a clear trace draws with no pair marked (and a PNG shows its last frame)."""
    from sim.map import arterial_map
    from sim.render import render_episode

    target.parent.mkdir(parents=True, exist_ok=True)
    highlight, labels, step, note = (), (), None, "no contact"
    if conf.contacts:
        first = min(conf.contacts, key=lambda c: (c.step, c.time_of_contact))
        slot_of = {int(a): k for k, a in enumerate(rec.slot_agent) if a >= 0}
        highlight = (slot_of[first.agent_i], slot_of[first.agent_j])
        labels = (str(first.agent_i), str(first.agent_j))
        step = first.step
        at = (step + first.time_of_contact) * dt_s  # a swept contact lies that fraction into the step from its pose
        note = f"agents {first.agent_i}, {first.agent_j}: {first.kind} {first.pair} contact at {at:.2f} s"
    return render_episode(
        arterial_map(),
        rec.poses,
        rec.status,
        rec.is_vehicle,
        rec.half,
        target,
        dt_s,
        highlight=highlight,
        png_step=step,
        note=note,
        focus_m=12.0,
        labels=labels,
    )


def _nmpc_solver_argument(s: argparse.ArgumentParser, help_text: str, wide_search: bool = False) -> None:
    s.add_argument("--nmpc-solver", choices=NMPC_SOLVERS, default="ipopt", help=help_text)
    if wide_search:
        s.add_argument(
            "--nmpc-wide-search",
            action="store_true",
            help="where no NMPC start is feasible, a second pass from up to 38 more starts (NMPCConfig.wide_search): "
            "fewer 'unsafe' and 'no safe action' verdicts that are misses of the local solver",
        )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dmps-verify",
        description="Safety checks of learned multi-agent controllers (DMPS-MAPPO and its baselines) at an"
        " unsignalised intersection: simulate, train, evaluate, compare against the CBF-QP and the NMPC, falsify.",
        epilog="Start with: dmps-verify falsify --budget 256 --out runs/demo (a CMA-ES campaign against the"
        " shipped DMPS-MAPPO, every collision confirmed by FCL). Exit codes: 0 success, 2 invalid input.",
    )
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
    s.add_argument(
        "--fresh", action="store_true", help="re-run every seed (default: reuse the metrics cached beside a checkpoint)"
    )
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("scenario", help="write a generated scenario file to start from")
    s.add_argument("--density", default="dense", choices=tuple(DENSITIES))
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_scenario)

    s = sub.add_parser("layout", help="plot the map with its conflict points")
    s.add_argument("--out", default="docs/layout.png")
    s.set_defaults(func=cmd_layout)

    s = sub.add_parser("compare", help="DMPS against the CBF-QP and the MPC-optimal safe action")
    s.add_argument("--scenario", default="dense", help="a scenario JSON file or a density (generated from --seed)")
    s.add_argument("--agent", type=int, help="slot index of the agent (vehicles first)")
    s.add_argument("--t", type=float, help="time of the state, s")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--checkpoint", help="a training output folder (default: the shipped DMPS-MAPPO)")
    s.add_argument("--grid", type=int, default=21, help="safe-set map cells per axis")
    s.add_argument("--episodes", type=int, help="sweep the critical states of N episodes instead")
    s.add_argument("--max-states", type=int, default=60, help="sweep: states compared in all")
    s.add_argument(
        "--recording",
        help="a saved recording of the counterexample given as --scenario (scripts/save_recording.py): its"
        " confirmed trace is read instead of replayed, so that the state is the same on any CPU",
    )
    _nmpc_solver_argument(
        s,
        "the NMPC's solver for the MPC-optimal action and every safe-continuation test (ipopt+fatrop: every "
        "start through both; IPOPT alone can miss safe continuations, docs/RESULTS.md)",
        wide_search=True,
    )
    s.add_argument("--out", default="runs/compare")
    s.set_defaults(func=cmd_compare)

    s = sub.add_parser("shield-check", help="closed loop: MPC shield vs CBF-QP with exact predictions")
    s.add_argument("--cases", type=int, default=200)
    s.add_argument("--steps", type=int, default=15, help="steps per case (the NMPC horizon covers the run)")
    s.add_argument("--seed", type=int, default=0, help="first case seed")
    s.add_argument(
        "--no-swept-bound",
        action="store_true",
        help="the NMPC keeps only radii plus margin at its sampled instants (NMPCConfig.swept_bound off)",
    )
    _nmpc_solver_argument(
        s,
        "the NMPC's solver for the feasible start and the shield (ipopt+fatrop: Fatrop where IPOPT fails)",
    )
    s.add_argument("--out", default="docs/results")
    s.set_defaults(func=cmd_shield_check)

    s = sub.add_parser("falsify", help="search spawn timings for collisions, confirmed with FCL (resumes)")
    s.add_argument("--budget", type=int, default=10_000, help="simulated episodes")
    s.add_argument("--sampler", default="cmaes", help="uniform, sobol, halton, cross-entropy or cmaes")
    s.add_argument("--seed", type=int, default=0, help="sampler seed")
    s.add_argument("--batch-size", type=int, default=64, help="points per generation, simulated at once")
    s.add_argument("--scenario", default="dense", help="base scenario: a density (from --base-seed) or a file")
    s.add_argument("--base-seed", type=int, default=0)
    s.add_argument(
        "--search-speeds", action="store_true", help="search the agents' initial speeds too (50-100%% of top speed)"
    )
    s.add_argument(
        "--search-routes", action="store_true", help="search the agents' lanes and corridors (and robots' directions)"
    )
    s.add_argument("--controller", default="policy", help="policy (default: shipped DMPS-MAPPO), a variant, scripted")
    s.add_argument("--checkpoint", default="", help="with --controller policy: a training output folder")
    s.add_argument("--out", default="runs/falsify", help="campaign folder; an existing one is resumed")
    s.add_argument(
        "--backend", default="local", choices=("local", "ray"), help="where episodes run (ray: pip install .[ray])"
    )
    s.add_argument(
        "--objective",
        default="robustness",
        choices=("robustness", "divergence"),
        help="minimise the weighted robustness, or maximise DMPS's divergence from the MPC at critical states",
    )
    s.add_argument(
        "--states-per-episode", type=int, default=2, help="with --objective divergence: NMPC solves per episode"
    )
    _nmpc_solver_argument(
        s,
        "the NMPC's solver for the divergence objective and stage (IPOPT is the reference; Fatrop solves the "
        "same NLP, docs/BENCHMARKS.md; ipopt+fatrop runs every start through both)",
        wide_search=True,
    )
    s.add_argument("--workers", type=int, default=2, help="with --backend ray: actors, one chunk of a batch each")
    s.add_argument("--worker-threads", type=int, default=1, help="with --backend ray: torch threads per actor")
    s.add_argument("--ray-address", default="", help="with --backend ray: a running cluster (default: start one here)")
    s.add_argument(
        "--divergence-episodes",
        type=int,
        default=0,
        help="then compare DMPS with the MPC-optimal action on the critical states of the K least robust episodes",
    )
    s.add_argument("--divergence-states", type=int, default=60, help="states the divergence stage compares in all")
    s.add_argument(
        "--repeats",
        type=int,
        default=1,
        help="R seeded campaigns (seeds SEED..SEED+R-1, one folder each) and their ARCH-style summary, repeats.json",
    )
    s.set_defaults(func=cmd_falsify)

    s = sub.add_parser("replay", help="re-simulate a counterexample file to its identical trace")
    s.add_argument("file")
    s.add_argument("--controller", default="policy", help="as for falsify")
    s.add_argument("--checkpoint", default="", help="with --controller policy: a training output folder")
    s.add_argument(
        "--render",
        choices=("gif", "png"),
        help="also draw the replayed trace, the first contact's pair outlined (png: the frame of that contact)",
    )
    s.add_argument("--out", default="runs/replay", help="with --render: the folder for <file stem>.gif/.png")
    s.set_defaults(func=cmd_replay)

    s = sub.add_parser("bench", help="benchmarks (sim, dmps, safety, train, falsify)")
    s.add_argument("target", choices=("sim", "dmps", "safety", "train", "falsify"))
    s.add_argument("--falsify-episodes", type=int, default=32, help="bench falsify: dense episodes a repeat")
    s.add_argument(
        "--ray-workers",
        type=int,
        default=0,
        help="bench falsify: also time the same episodes on N Ray actors (pip install .[ray]), against the local run",
    )
    s.add_argument("--variants", default="all", help="bench train: comma-separated variants, or all")
    s.add_argument("--iterations", type=int, default=4, help="bench train: timed iterations per density")
    s.add_argument(
        "--warmup",
        type=int,
        default=7,
        help="bench train: untimed iterations per density first, over which the scenes' starts are staggered",
    )
    s.add_argument("--scenes", type=int, default=2, help="bench safety: dense scenes")
    s.add_argument("--nmpc-agents", type=int, default=8, help="bench safety: agents the NMPC is timed on")
    s.add_argument(
        "--nmpc-solver",
        default="ipopt",
        help="bench safety: NMPC solvers, comma-separated, ipopt first (ipopt,fatrop: Fatrop on the same solves too)",
    )
    s.add_argument(
        "--shipped-latent",
        type=int,
        default=None,
        help="bench dmps: the shipped latent (and hidden) size (default: the checkpoint's)",
    )
    s.add_argument(
        "--shipped-horizon", type=int, default=None, help="bench dmps: the shipped H (default: the checkpoint's)"
    )
    s.add_argument(
        "--batched-calls", type=int, default=30, help="bench dmps: timed batched corrections (median reported)"
    )
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--batch-sizes", default="1,64,256")
    s.add_argument("--steps", type=int, default=20, help="timed steps (bench safety: consecutive states)")
    s.add_argument("--repeats", type=int, default=3)
    s.add_argument("--no-compile", action="store_true", help="eager PyTorch only")
    s.add_argument("--no-peer", action="store_true", help="skip VMAS")
    s.set_defaults(func=cmd_bench)
    return p


def _check_args(args) -> None:
    for name in (
        "episodes",
        "batch_size",
        "steps",
        "repeats",
        "num_envs",
        "rollout_len",
        "checkpoint_every",
        "iterations",
        "batched_calls",
        "budget",
        "falsify_episodes",
        "divergence_states",
        "repeats",
    ):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            raise ScenarioError(f"--{name.replace('_', '-')}", f"must be >= 1, got {v}")
    if getattr(args, "divergence_episodes", 0) < 0:
        raise ScenarioError("--divergence-episodes", f"must be >= 0, got {args.divergence_episodes}")
    if getattr(args, "ray_workers", 0) < 0:
        raise ScenarioError("--ray-workers", f"must be >= 0, got {args.ray_workers}")
    if getattr(args, "warmup", None) is not None and args.warmup < 0:
        raise ScenarioError("--warmup", f"must be >= 0, got {args.warmup}")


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
