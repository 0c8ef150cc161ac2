"""``hitl-app``: the command line. Thin: parse, load config, call one function, report.

Every expected failure (a bad config, a foreign log file, a missing file) is one line on
stderr and exit code 2; nothing the user typed produces a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

from hitl_app.errors import HitlError
from hitl_app.study.scheduler import add_scheduler_timeout

EXIT_USAGE = 2


def _fmt(v, digits: int = 4) -> str:
    return "[" + ", ".join(f"{x:.{digits}g}" for x in v) + "]"


def _load(args) -> object:
    from hitl_app.config import apply_overrides, load_config, load_preset

    cfg = load_config(args.config) if getattr(args, "config", None) else load_preset(args.preset)
    return apply_overrides(_with_model(cfg, args), getattr(args, "set", None) or [])


def _with_model(cfg, args):
    """The simulated participant replaced by ``--participant-model`` where given."""
    from hitl_app.config import with_participant_model

    name = getattr(args, "participant_model", None)
    return with_participant_model(cfg, name) if name else cfg


# --------------------------------------------------------------------------- design
def cmd_design(args) -> int:
    import numpy as np

    from hitl_app.games import design_automation, solve_nash

    cfg = _load(args)
    g = cfg.game.matrices()
    q_h = cfg.controller.design_Q_h or cfg.human.Q_h  # the human the design assumes
    Q_h = np.diag(q_h)
    R_hh = np.array([[cfg.human.R_hh]])
    d = design_automation(g["A"], g["B"], Q_h, R_hh, g["Q_g"], g["R_g"], X0=g["X0"])
    out = {
        "preset": args.preset if not getattr(args, "config", None) else str(args.config),
        "X0": "x0 x0'" if cfg.game.x0 is not None else "identity",
        "x0": cfg.game.x0,
        "Q_h": list(q_h),
        "Q_a": d.q_a.tolist(),
        "R_aa": 1.0,
        "K_h": d.K_h.ravel().tolist(),
        "K_a": d.K_a.ravel().tolist(),
        "J_g": d.J_g,
        "eigenvalues_real": sorted(d.nash.eigenvalues.real.tolist()),
        "converged": d.converged,
        "iterations": d.iterations,
        "nash_solves": d.evaluations,
    }
    changes = []
    for ch in cfg.human.schedule:
        if ch.Q_h is None:  # (a tracker's change of gain: no cost, no equilibrium)
            continue
        sol = solve_nash(g["A"], g["B"], [np.diag(ch.Q_h), d.Q_a], [R_hh, np.eye(1)], K0=d.nash)
        changes.append({"t_s": ch.t_s, "Q_h": ch.Q_h, "K_h": sol.K[0].ravel().tolist()})
    out["after_changes_with_this_automation"] = changes
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"Offline design of the automation for {out['preset']}")
    print(f"  J_g = trace(P_g X0), X0 = {out['X0']}")
    print(f"  human     Q_h = diag{_fmt(q_h)}, R_hh = {cfg.human.R_hh:g}")
    print(f"  global    Q_g = diag{_fmt(cfg.game.Q_g)}, R_g = diag{_fmt(cfg.game.R_g)}")
    print(f"  automation Q_a = diag{_fmt(d.q_a)}, R_aa = 1")
    print(f"  K_h = {_fmt(d.K_h.ravel(), 3)}    K_a = {_fmt(d.K_a.ravel(), 3)}")
    print(f"  J_g = {d.J_g:.6g}; closed-loop Re(eig) = {_fmt(out['eigenvalues_real'], 3)}")
    print(
        f"  converged: {d.converged} ({d.iterations} BFGS iterations, {d.evaluations} Nash solves)"
    )
    for ch in changes:
        print(
            f"  after the change at {ch['t_s']:g} s to Q_h = diag{_fmt(ch['Q_h'])}: "
            f"K_h = {_fmt(ch['K_h'], 3)} (same automation)"
        )
    return 0


# --------------------------------------------------------------------------- bench
def cmd_bench(args) -> int:
    import contextlib

    from hitl_app.bench import as_json, format_report, run_benchmarks

    groups = [g for g in (args.only or "").split(",") if g]
    try:
        # libraries print progress (viser: "Server stopped"): keep stdout for the report
        with contextlib.redirect_stdout(sys.stderr):
            results = run_benchmarks(
                groups or None,
                quick=args.quick,
                renderer=args.renderer,
                robust_seeds=_seed_list(args.seeds) if args.seeds else None,
                jobs=args.jobs,
            )
    except ValueError as err:
        raise HitlError(str(err)) from None
    if args.json:
        print(json.dumps(as_json(results), indent=2))
    else:
        print(format_report(results))
    return 0


def _seed_list(text: str) -> list[int]:
    """``"0-9"`` or ``"3,5,1000-1004"``: the seeds, in order; a one-line error otherwise."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            a, _, b = part.strip().partition("-")
            seeds += list(range(int(a), int(b) + 1)) if b else [int(a)]
    except ValueError:
        raise HitlError(f"--seeds {text!r}: expected seeds such as 0-9 or 3,5,1000-1004") from None
    if not seeds or min(seeds) < 0:
        raise HitlError(f"--seeds {text!r}: expected non-negative seeds")
    return seeds


# --------------------------------------------------------------------------- simulate
def cmd_simulate(args) -> int:
    from hitl_app.config import CONTROLLER_MODES, apply_overrides, load_preset
    from hitl_app.report import write_summary_table
    from hitl_app.session.logged_run import simulate_modes

    cfg = _with_model(load_preset(args.scenario), args) if not args.config else _load(args)
    overrides = list(args.set or [])
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    cfg = apply_overrides(cfg, overrides)
    modes = tuple(m for m in (args.modes or ",".join(CONTROLLER_MODES)).split(",") if m)
    bad = [m for m in modes if m not in CONTROLLER_MODES]
    if bad:
        raise HitlError(f"unknown mode(s) {bad}; known: {', '.join(CONTROLLER_MODES)}")
    out, summary = simulate_modes(
        cfg, args.out, modes=modes, sessions_root=args.sessions, figures=not args.no_figures
    )
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(write_summary_table(summary))
    share = summary.get("adaptive_share_of_oracle_improvement")
    if share is not None:
        print(
            f"adaptive reaches {100 * share:.0f} % of the oracle's improvement over fixed"
            " after the change (RMSE of d_m)"
        )
    print(f"written to {out}")
    return 0


# --------------------------------------------------------------------------- run
def cmd_run(args) -> int:
    from hitl_app.log.paths import SessionIds
    from hitl_app.session.runtime import LiveSession, run_live

    cfg = _load(args)  # --participant has the one choice "sim": people steer through serve
    session = LiveSession(
        cfg,
        source="sim",
        sessions_dir=args.sessions,
        ids=SessionIds(args.study, args.participant_id, args.session, args.condition),
        duration_s=args.duration,
        on_tick=(lambda snap: print(f"tick {snap.k}", flush=True)) if args.heartbeat else None,
    )
    print(f"logging to {session.path}", flush=True)
    result = run_live(session)
    timing = result.timing
    report = {
        "log": str(result.path),
        "reason": result.reason,
        "ticks": result.ticks,
        "overruns": timing.get("overruns"),
        "missed": timing.get("missed"),
        "jitter_p50_ms": timing.get("jitter_p50_ms"),
        "jitter_p99_ms": timing.get("jitter_p99_ms"),
        "compute_p50_ms": timing.get("compute_p50_ms"),
        "compute_p99_ms": timing.get("compute_p99_ms"),
        "adaptations_accepted": result.adaptations_accepted,
        "adaptations_rejected": result.adaptations_rejected,
        "adaptation_ms": result.adaptation_compute_ms,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"session {result.reason}: {result.ticks} ticks -> {result.path}")
    print(
        "timing: overruns {overruns}, missed {missed}; jitter p50 {j50:.3f} ms, p99 {j99:.3f} ms;"
        " compute p50 {c50:.3f} ms, p99 {c99:.3f} ms".format(
            overruns=report["overruns"],
            missed=report["missed"],
            j50=report["jitter_p50_ms"] or 0,
            j99=report["jitter_p99_ms"] or 0,
            c50=report["compute_p50_ms"] or 0,
            c99=report["compute_p99_ms"] or 0,
        )
    )
    a = result.adaptation_compute_ms
    if a.get("count"):
        print(
            f"adaptations: {result.adaptations_accepted} accepted,"
            f" {result.adaptations_rejected} rejected; compute p50 {a['p50']:.2f} ms,"
            f" p99 {a['p99']:.2f} ms"
        )
    return 0


# --------------------------------------------------------------------------- replay, recover
def cmd_replay(args) -> int:
    from hitl_app.session.replay import replay_session

    if args.view:  # watch it: the participant's scene and the console's plots, in a page
        from hitl_app.gui.replay_view import watch

        if Path(args.file).is_dir():
            raise HitlError(f"--view shows one session log, not a folder: {args.file}")
        if args.json:
            raise HitlError("--view serves a page and --json prints a report: choose one")
        return watch(
            args.file, args.set or [], host=args.host, port=args.port, page_port=args.page_port
        )
    if Path(args.file).is_dir():  # a whole folder (a study): the batch replay
        return _replay_folder(args)
    result = replay_session(args.file, args.set or [])
    summary = result.summary()
    if args.json:
        print(json.dumps(summary, allow_nan=False, default=float))
        return 0
    print(
        f"{args.file}: {summary['ticks']} ticks ({summary['duration_s']:.1f} s)"
        f"{', CRASHED (no end record)' if summary['crashed'] else ''}"
        f"{', DAMAGED' if summary['damaged'] else ''}; ended: {summary['end_reason']}"
    )
    if summary["ticks_logged"] != summary["ticks"]:
        partial = summary["partial_ticks"]
        print(
            f"  {summary['ticks_logged']} ticks logged, {summary['ticks']} whole ones replayed"
            + (f"; partial (a value lost): {partial[:10]}" if partial else "")
        )
    if summary["damaged"]:
        print(f"  damage: {summary['damage']}; the replay went on after each gap")
    print(
        f"  participant {summary['participant']}, session {summary['session']},"
        f" condition {summary['condition']}"
    )
    print(
        f"  RMSE d_m = {summary['rmse']:.4g} m"
        + (
            f" (before {summary['rmse_before']:.4g}, after {summary['rmse_after']:.4g})"
            if summary.get("rmse_after") is not None
            else ""
        )
    )
    if summary.get("J_g") is not None:
        print(f"  J_g incurred = {summary['J_g']:.4g}")
    if (wi := summary.get("whatif")) is not None:
        jg = f", J_g incurred = {wi['J_g']:.4g}" if wi["J_g"] is not None else ""
        print(
            f"  what-if ({' '.join(args.set)}): RMSE d_m = {wi['rmse']:.4g} m{jg}"
            f" (logged: {summary['rmse']:.4g} m"
            + (f", {summary['J_g']:.4g}" if summary.get("J_g") is not None else "")
            + f"); the participant modelled as {wi['model']}"
        )
    print(
        f"  adaptations: {summary['adaptations_accepted']} accepted,"
        f" {summary['adaptations_rejected']} rejected"
        f" ({'as logged' if summary['faithful'] else 'what-if: ' + ' '.join(args.set)})"
    )
    if summary["final_K_h_hat"] is not None:
        print(
            f"  final K_h_hat = {_fmt(summary['final_K_h_hat'], 3)},"
            f" K_a = {_fmt(summary['final_K_a'], 3)}"
        )
    print(f"  re-run vs logged estimates: max |diff| = {summary['max_abs_diff']:.3g}")
    if summary["timing"]:
        tm = summary["timing"]
        print(
            f"  loop: jitter p50 {tm['jitter_p50_ms']:.3f} ms, p99 {tm['jitter_p99_ms']:.3f} ms,"
            f" overruns {tm['overruns']}"
        )
    return 0


def _replay_folder(args) -> int:
    from hitl_app.sweep.batch import as_json, format_sessions, replay_folder

    result = replay_folder(
        args.file,
        args.set or [],
        out=args.out,
        scheduler=args.scheduler,
        scheduler_timeout_s=args.scheduler_timeout,
        workers=args.workers,
        echo=None if args.json else (lambda s: print(s, file=sys.stderr)),
    )
    if args.json:
        print(as_json(result))
        return 0
    print(format_sessions(result.table))
    print(f"{result.plan.spec.logs}: {result.table.num_rows} logs -> {result.out}/results.csv")
    return 0


def cmd_recover(args) -> int:
    from hitl_app.log.recover import recover_session

    out = recover_session(args.file)
    print(f"{out}" if out != Path(args.file) else f"{args.file} is complete: nothing to recover")
    return 0


def cmd_export(args) -> int:
    from hitl_app.log.export import export_sessions

    topics = [t for arg in args.topics or [] for t in arg.split(",") if t]
    result = export_sessions(
        args.source,
        fmt=args.format,
        topics=topics or None,
        out=args.out,
        warn=lambda why: print(f"warning: {why}", file=sys.stderr),
    )
    print(
        f"{result.out}: {result.sessions} session(s), {len(result.files)} files,"
        f" {result.rows} rows in {result.seconds:.2f} s"
    )
    return 0


# --------------------------------------------------------------------------- serve
def cmd_serve(args) -> int:
    from hitl_app.serve.app import ServeOptions, serve

    cfg = _load(args) if (args.config or args.set) else None
    opts = ServeOptions(
        preset=args.preset,
        config=cfg,
        host=args.host,
        port=args.port,
        console_host=args.console_host,
        console_port=args.console_port,
        page_port=args.page_port,
        sessions_dir=args.sessions,
        participant=args.participant_id,
        study=args.study,
        mode=args.condition,
        device=args.device,
        duration_s=args.duration,
        autostart=not args.manual,
        one_session=args.one_session,
        simulated=args.pilot,
        in_process=args.in_process,
        max_watchers=args.max_watchers,
    )
    return serve(opts, echo=lambda s: print(s, flush=True))


# --------------------------------------------------------------------------- sweep
def cmd_sweep(args) -> int:
    from hitl_app.sweep import load_sweep, run_sweep

    spec, base_dir = load_sweep(args.sweep)
    result = run_sweep(
        spec,
        args.out or Path("sweeps") / spec.name,
        base_dir=base_dir,
        scheduler=args.scheduler,
        scheduler_timeout_s=args.scheduler_timeout,
        workers=args.workers,
        figures=not args.no_figures,
        source=str(args.sweep),
        echo=lambda s: print(s, file=sys.stderr),
    )
    print(
        f"{result.ran} task(s) run, {result.skipped} already done"
        + (f" ({result.workers} workers, {result.wall_s:.1f} s)" if result.ran else "")
    )
    print("written: " + ", ".join(str(p) for p in result.files))
    return 0


def _add_engine_args(p: argparse.ArgumentParser, *, out_help: str) -> None:
    p.add_argument("--out", type=Path, help=out_help)
    p.add_argument(
        "--scheduler", metavar="ADDRESS", help="a Dask scheduler (tcp://host:8786); default: here"
    )
    add_scheduler_timeout(p)
    p.add_argument("--workers", type=int, help="local worker processes (default: the cores)")


def _register_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="a parameter sweep on Dask: simulate or replay, resumable")
    p.add_argument("sweep", help="a sweep file (TOML/JSON) or a built-in sweep (jg-choice)")
    _add_engine_args(p, out_help="its folder (default: sweeps/<name>; rerun to resume)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.set_defaults(func=cmd_sweep)


# --------------------------------------------------------------------------- config check, schema
def cmd_config_check(args) -> int:
    """A session config, a study or a sweep file (told apart by their keys; a sweep's every
    cell is built): every error on its own line with its field path, exit 2; one OK line."""
    from hitl_app.config import validate_config
    from hitl_app.errors import ConfigError
    from hitl_app.study.config import is_study_data, read_data, validate_study
    from hitl_app.study.protocol import build_steps

    path = Path(args.file)
    try:
        data = read_data(path)
        if _is_sweep(data):
            print(_check_sweep(data, path))
        elif is_study_data(data):
            study = validate_study(data, source=str(path))
            steps = len(build_steps(study, [c.name for c in study.conditions]))
            print(
                f"{path}: OK (study {study.id}: {len(study.conditions)} conditions,"
                f" {len(study.blocks)} block(s), {steps} steps per participant)"
            )
        else:
            cfg = validate_config(data, source=str(path))
            print(
                f"{path}: OK (session config: scenario {cfg.scenario.name},"
                f" {cfg.scenario.duration_s:g} s, mode {cfg.controller.mode})"
            )
    except ConfigError as err:
        for line in str(err).splitlines():
            print(line, file=sys.stderr)
        return 2
    return 0


def _is_sweep(data) -> bool:
    from hitl_app.sweep.spec import is_sweep_data

    return is_sweep_data(data)


def _check_sweep(data, path: Path) -> str:
    """A sweep file: validated, and every cell's config built (the OK line)."""
    from hitl_app.sweep.spec import describe, plan_sweep, validate_sweep

    spec = validate_sweep(data, source=str(path))
    return (
        f"{path}: OK ({describe(spec, plan_sweep(spec, path.resolve().parent, source=str(path)))})"
    )


def cmd_config_schema(args) -> int:
    from hitl_app.config import SessionConfig
    from hitl_app.study.config import StudyConfig

    model = StudyConfig if args.study else SessionConfig
    print(json.dumps(model.model_json_schema(), indent=2))
    return 0


# --------------------------------------------------------------------------- the parser
#: ``hitl-app bench``'s groups, for ``--help`` without importing the benchmarks (the same
#: names as ``hitl_app.bench.GROUPS``; tests/test_cli_errors.py ties them)
BENCH_GROUPS = (
    "games", "sim", "replay", "session", "memory", "gui", "robust", "export", "rt", "sweep"
)  # fmt: skip


def _add_model_arg(p: argparse.ArgumentParser) -> None:
    from hitl_app.config import participant_model_names

    p.add_argument(
        "--participant-model",
        choices=participant_model_names(),
        help="the simulated participant's model (default: the preset's, ideal)",
    )


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper", help="built-in preset (default: paper)")
    p.add_argument("--config", type=Path, help="a TOML or JSON config file instead of a preset")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a setting, e.g. controller.forgetting=0.99 (repeatable)",
    )


def _register_session_commands(sub) -> None:
    from hitl_app.config import CONTROLLER_MODES

    modes = ", ".join(CONTROLLER_MODES)
    p = sub.add_parser("simulate", help=f"the paper's study headless: {modes}")
    p.add_argument("--scenario", default="paper", help="scenario preset (default: paper)")
    p.add_argument("--config", type=Path, help="a config file instead of a preset")
    p.add_argument("--out", type=Path, help="output folder (default: a new one under sessions/)")
    p.add_argument("--sessions", type=Path, default=Path("sessions"), help=argparse.SUPPRESS)
    p.add_argument("--seed", type=int, help="seed (default: the preset's)")
    p.add_argument("--modes", help=f"comma-separated subset of {','.join(CONTROLLER_MODES)}")
    _add_model_arg(p)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a setting")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--json", action="store_true", help="print summary.json")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("run", help="a headless real-time session with the simulated participant")
    _add_config_args(p)
    p.add_argument("--participant", default="sim", choices=["sim"], help="who steers")
    _add_model_arg(p)
    p.add_argument("--participant-id", default="SIM01", help="participant id in the log")
    p.add_argument("--study", default="adhoc", help="study id in the log")
    p.add_argument("--session", default="1", help="session id in the log")
    p.add_argument("--condition", help="condition (default: the controller mode)")
    p.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
    p.add_argument("--sessions", type=Path, default=Path("sessions"), help="log folder")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument(
        "--heartbeat", action="store_true", help="print 'tick N' after every tick (supervision)"
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("replay", help="re-run estimation, identification and design from a log")
    p.add_argument("file", type=Path, help="a session log, or a folder: every log in it")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="what-if override")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--view",
        action="store_true",
        help="watch the log: the participant's scene and the console's plots in a browser, with"
        " play/pause, speed, a timeline and the events (prints the URL; with --set, the"
        " what-if's gains and tip beside the logged ones)",
    )
    p.add_argument("--host", default="127.0.0.1", help="--view: the address it serves on")
    p.add_argument("--port", type=int, default=0, help="--view: the scene's port (0: any free)")
    p.add_argument("--page-port", type=int, default=0, help="--view: the page's port (0: any)")
    _add_engine_args(p, out_help="a folder: where its table goes (default: DIR-replay)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser(
        "recover",
        help="write a valid, indexed copy of a crashed or damaged log beside it",
        description="Write a valid, indexed copy of a crashed (no end record) or damaged (a"
        " chunk's CRC fails) session log beside it, NAME.recovered.mcap (-2, ... if"
        " taken); the original is never changed. A complete log needs nothing: it says so.",
    )
    p.add_argument("file", type=Path, help="the session log (.mcap) to recover")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser(
        "export",
        help="session logs as tidy tables, one per channel (Parquet, CSV), or for Foxglove",
    )
    p.add_argument("source", type=Path, metavar="FILE_OR_DIR", help="a log or a folder of logs")
    p.add_argument(
        "--format",
        choices=["parquet", "csv", "foxglove"],
        default="parquet",
        help="parquet, csv (tables) or foxglove (a copy of each log with the 3D scene and the"
        " layout; default: %(default)s)",
    )
    p.add_argument(
        "--topics", nargs="+", metavar="TOPIC", help="channels to export, e.g. /control (all)"
    )
    p.add_argument("--out", type=Path, help="output folder (default: export-FORMAT beside)")
    p.set_defaults(func=cmd_export)


#: The most worker processes ``--workers`` and ``--jobs`` start (each holds 0.1 to 0.3 GB:
#: 64 fit a 24 GB machine with room for the data).
MAX_PROCESSES = 64
#: The most simulated participants ``study simulate --participants`` plans (each a full
#: counterbalanced schedule of trials, each trial a log).
MAX_PARTICIPANTS = 10_000
#: The most watchers ``--max-watchers`` allows (each is a scene serialisation per tick).
MAX_WATCHERS_LIMIT = 32


def _register_serve(sub) -> None:
    from hitl_app.config import PERSON_DEVICES, PERSON_MODES

    p = sub.add_parser("serve", help="the study: participant view, experimenter console, gamepad")
    _add_config_args(p)
    p.add_argument("--host", default="127.0.0.1", help="address of the participant's pages")
    p.add_argument("--port", type=int, default=8080, help="participant view (viser) port")
    p.add_argument("--page-port", type=int, default=8090, help="wrapper page + gamepad port")
    p.add_argument(
        "--console-host", default="127.0.0.1", help="console address (default: localhost only)"
    )
    p.add_argument("--console-port", type=int, default=8081, help="experimenter console port")
    p.add_argument("--sessions", type=Path, default=Path("sessions"), help="log folder")
    p.add_argument("--participant-id", default="P01", help="participant id of the first session")
    p.add_argument(
        "--study",
        default="adhoc",
        metavar="ID_OR_STUDY",
        help=(
            "a built-in study (paper-study, quick-study) or a study TOML file: preselected in"
            " the console's Study tab, which runs it (nothing autostarts; logs in"
            " SESSIONS/<study id>/); anything else: the study id of ad-hoc sessions' logs"
        ),
    )
    p.add_argument(
        "--condition",
        choices=PERSON_MODES,
        help=f"controller mode: {', '.join(PERSON_MODES)} (default: the preset's, adaptive for"
        " paper)",
    )
    p.add_argument(
        "--device",
        choices=PERSON_DEVICES,
        help=f"the participant's input device: {', '.join(PERSON_DEVICES)} (default: the"
        " preset's input.device, slider for the built-in presets; refused with --study: a"
        " study's device is its file's [input] device)",
    )
    p.add_argument("--duration", type=float, help="seconds (default: the scenario's)")
    p.add_argument(
        "--manual", action="store_true", help="start sessions from the console only (no autostart)"
    )
    p.add_argument(
        "--one-session",
        action="store_true",
        help="autostart one session only: a page reopened after it shows 'wait for the"
        " experimenter' (default: every later connection starts the next session, for the"
        " next participant, after the instructions)",
    )
    p.add_argument("--pilot", action="store_true", help="autostart with the simulated participant")
    p.add_argument(
        "--in-process",
        action="store_true",
        help=(
            "run sessions in the server's process, not in a process of their own (debugging;"
            " ticks are late more often while a browser is connected)"
        ),
    )
    from hitl_app.gui.guard import MAX_WATCHERS

    p.add_argument(
        "--max-watchers",
        type=int,
        default=MAX_WATCHERS,
        help=f"view-only links open at once (0 to {MAX_WATCHERS_LIMIT}; default {MAX_WATCHERS})",
    )
    p.set_defaults(func=cmd_serve)


def _register_config(sub) -> None:
    p = sub.add_parser("config", help="check a config, study or sweep file; print JSON schemas")
    csub = p.add_subparsers(dest="config_command", required=True)
    q = csub.add_parser("check", help="validate a session config, a study or a sweep file")
    q.add_argument("file", type=Path)
    q.set_defaults(func=cmd_config_check)
    q = csub.add_parser("schema", help="print the JSON Schema of a session config")
    q.add_argument("--study", action="store_true", help="the schema of a study file instead")
    q.set_defaults(func=cmd_config_schema)


def _register_study(sub) -> None:
    from hitl_app.study.cli import register_study_commands

    register_study_commands(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hitl-app",
        description="Human-in-the-loop studies of adaptive shared control (LQ differential games)",
    )
    from hitl_app import __version__

    parser.add_argument("--version", action="version", version=f"hitl-app {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("design", help="print the offline design of the automation")
    _add_config_args(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("bench", help="benchmarks with baselines side by side")
    p.add_argument(
        "--only",
        metavar="GROUP[,GROUP...]",
        help=f"comma-separated groups, of {', '.join(BENCH_GROUPS)} (default: all of them)",
    )
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.add_argument(
        "--renderer",
        choices=("swiftshader", "llvmpipe"),  # hitl_app.bench.gui.RENDERERS (a test ties them)
        help="how the gui group's headless Chromium draws WebGL without a GPU (default llvmpipe)",
    )
    p.add_argument(
        "--seeds", help="seeds of the robustness grid (robust), e.g. 0-9 or 3,5,1000-1004"
    )
    p.add_argument(
        "--jobs", type=int, default=2, help="worker processes of the robustness grid (default 2)"
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_bench)

    for register in (
        _register_session_commands,
        _register_sweep,
        _register_serve,
        _register_config,
        _register_study,
    ):
        register(sub)
    return parser


def check_args(args) -> None:
    """The flags every command shares, checked before anything starts (one line each, exit
    2): durations, ports, hosts, seeds and the sessions folder."""
    import os

    from hitl_app.config import MAX_DURATION_S

    d = getattr(args, "duration", None)
    if d is not None and not (math.isfinite(d) and 0 < d <= MAX_DURATION_S):
        raise HitlError(f"--duration {d:g} is not a duration: use more than 0 s, at most 4 h")
    seed = getattr(args, "seed", None)
    if seed is not None and seed < 0:
        raise HitlError(f"--seed {seed} is negative: seeds are integers >= 0")
    if seed is not None and seed > 2**63 - 1:
        raise HitlError(f"--seed {str(seed)[:30]}...: seeds are at most 2**63 - 1")
    for flag, most in (("workers", MAX_PROCESSES), ("jobs", MAX_PROCESSES),
                       ("participants", MAX_PARTICIPANTS)):  # fmt: skip
        n = getattr(args, flag, None)
        if n is not None and not 1 <= n <= most:
            raise HitlError(
                f"--{flag} {n}: use 1 to {most}"
                + (" (each is a process of its own)" if most == MAX_PROCESSES else "")
            )
    scheduler = getattr(args, "scheduler", None)
    if scheduler is not None:  # "" too: refused, not silently run here
        from hitl_app.study.scheduler import check_address as check_scheduler

        check_scheduler(scheduler)
    wait = getattr(args, "scheduler_timeout", None)
    if wait is not None and not (math.isfinite(wait) and wait > 0):
        raise HitlError(f"--scheduler-timeout {wait:g} is not a duration: use seconds above 0")
    w = getattr(args, "max_watchers", None)
    if w is not None and not 0 <= w <= MAX_WATCHERS_LIMIT:
        raise HitlError(
            f"--max-watchers {w}: use 0 to {MAX_WATCHERS_LIMIT} (each watcher costs the"
            " participant's view a scene update a tick)"
        )
    if hasattr(args, "console_host"):  # serve: its three servers
        from hitl_app.gui.guard import check_address

        for host, port in (
            ("host", "port"),
            ("host", "page_port"),
            ("console_host", "console_port"),
        ):
            check_address(
                getattr(args, host),
                getattr(args, port),
                host_flag="--" + host.replace("_", "-"),
                port_flag="--" + port.replace("_", "-"),
            )
    sessions = getattr(args, "sessions", None)
    if isinstance(sessions, Path):
        folder = sessions
        while not folder.exists() and folder != folder.parent:
            folder = folder.parent
        if not folder.is_dir():
            raise HitlError(f"--sessions {sessions}: {folder} is a file, not a folder")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise HitlError(f"--sessions {sessions}: {folder} is not writable")


# --------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_args(args)
        return int(args.func(args) or 0)
    except HitlError as err:
        msg = str(err).strip().replace("\n", "; ")
        print(f"hitl-app {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # `hitl-app ... | head`: the reader has what it wanted
        # (before OSError, its base class); stdout to /dev/null so that the interpreter's
        # final flush does not raise again (the recipe of Python's signal docs)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except FileNotFoundError as err:
        print(f"hitl-app {args.command}: error: {err.filename}: no such file", file=sys.stderr)
        return EXIT_USAGE
    except OSError as err:  # a full disk, a read-only folder, no permission: the one line
        where = f"{err.filename}: " if err.filename else ""
        print(f"hitl-app {args.command}: error: {where}{err.strerror or err}", file=sys.stderr)
        return EXIT_USAGE
    except (RecursionError, OverflowError, MemoryError) as err:  # a value beyond any limit
        from hitl_app.config import beyond_reason

        why = "out of memory" if isinstance(err, MemoryError) else beyond_reason(err)
        print(f"hitl-app {args.command}: error: {why}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"hitl-app {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # `python -m hitl_app.cli` as `python -m hitl_app`
    raise SystemExit(main())
