"""The ``study`` subcommands (registered by ``hitl_app.cli.build_parser``).

- ``hitl-app study list``: the built-in studies.
- ``hitl-app study plan STUDY [--participant ID] [--pilot]``: the next (or a resumed)
  participant's order and steps; writes nothing.
- ``hitl-app study status DIR_OR_STUDY``: participants, progress (trials and practice apart),
  Latin-square balance.
- ``hitl-app study simulate STUDY --participants N [--jobs J] [--sessions DIR] [--seed S]``.
- ``hitl-app study summary DIR [--include-pilots] [--compare A,B]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hitl_app.errors import ConfigError
from hitl_app.study.scheduler import add_scheduler_timeout

EXIT_USAGE = 2


# --------------------------------------------------------------------------- study
def _study(args):
    from hitl_app.study.config import load_study

    study = load_study(args.study)
    if getattr(args, "seed", None) is not None:
        study = study.model_copy(update={"seed": args.seed})
    return study


def cmd_study_list(args) -> int:
    from hitl_app.study.config import load_study, study_names

    for name in study_names():
        print(f"{name:<16} {load_study(name).description}")
    return 0


def _describe_step(step) -> str:
    if step.kind == "break":
        return f"  {step.index:>2}  break     {step.duration_s:g} s"
    if step.kind == "questionnaire":
        where = {
            "end": "at the end",
            "condition": f"after condition {step.condition}",
        }.get(step.after, f"after #{step.session} {step.condition}")
        return f"  {step.index:>2}  questionnaire  {step.questionnaire.name} ({where})"
    where = f"block {step.block}, repetition {step.repetition}" if step.block else "practice"
    return (
        f"  {step.index:>2}  {step.kind:<8}  #{step.session} {step.condition:<14}"
        f" {step.duration_s:g} s ({where}, trial index {step.trial_index})"
    )


def cmd_study_plan(args) -> int:
    from hitl_app.study.protocol import assign_participant, scan_study, study_folder

    study = _study(args)
    folder = study_folder(study, args.sessions)
    state = scan_study(study, folder, warn=True)
    plan = assign_participant(study, folder, args.participant, pilot=args.pilot, state=state)
    pending = plan.pending(state)
    if args.json:
        out = {
            "study": study.id,
            "folder": str(folder),
            "participant": plan.participant,
            "participant_index": plan.index,
            "row": plan.row,
            "order": plan.order,
            "pilot": plan.pilot,
            "resumed": plan.resumed,
            "pending": [s.index for s in pending],
            "steps": [{k: v for k, v in vars(s).items() if k != "scenario"} for s in plan.steps],
        }
        print(json.dumps(out, indent=2))
        return 0
    kind = "resumed" if plan.resumed else "new"
    print(
        f"{study.id}: {kind} participant {plan.participant} (index {plan.index}"
        f"{', pilot' if plan.pilot else ''}), row {plan.row}: {' -> '.join(plan.order)}"
    )
    print(f"  folder {folder}; {len(pending)} of {len(plan.steps)} steps to run:")
    for step in pending:
        print(_describe_step(step))
    return 0


def cmd_study_status(args) -> int:
    from hitl_app.study.protocol import scan_study, study_folder, study_of_folder

    if Path(args.study).is_dir():  # a study folder, as `study summary` takes it
        folder = Path(args.study)
        study = study_of_folder(folder)
    else:
        study = _study(args)
        folder = study_folder(study, args.sessions)
    state = scan_study(study, folder, warn=True, check=True)
    print(f"{study.id}: {folder}, {len(state.logs)} logs")
    for pid in state.participants():
        plan = state.plan_of(pid)
        done = state.done_numbers(pid)
        asks = [s for s in plan.steps if s.kind == "questionnaire"]
        answered = state.answered_steps(pid)
        crashed = sum(e.crashed for e in state.entries(pid))
        damaged = [e for e in state.entries(pid) if e.damage]
        status = "complete" if plan.complete(state) else "in progress"
        trials = [s for s in plan.trials if s.kind == "trial"]
        practice = [s for s in plan.trials if s.kind == "practice"]
        print(
            f"  {pid:<10} row {plan.row} {' -> '.join(plan.order):<28}"
            f" {sum(s.number in done for s in trials)}/{len(trials)} trials"
            + (
                f", {sum(s.number in done for s in practice)}/{len(practice)} practice"
                if practice
                else ""
            )
            + (f", {len(answered)}/{len(asks)} questionnaires" if asks else "")
            + f", {status}"
            f"{f', {crashed} crashed log(s)' if crashed else ''}"
            f"{f', {len(damaged)} damaged log(s)' if damaged else ''}"
            f"{', pilot' if plan.pilot else ''}"
        )
        for e in damaged:
            print(f"    damaged: {e.path.name}: {e.damage}")
    done, busy = state.row_counts()
    print(f"  rows: completed {done}, in progress {busy} (pilots not counted)")
    return 0


def cmd_study_simulate(args) -> int:
    from hitl_app.study.simulated_study import simulate_study
    from hitl_app.study.summary import format_stats, summarize_study

    if args.participants < 1:
        raise ConfigError(f"--participants must be >= 1, got {args.participants}")
    study = _study(args)
    if not 0 <= args.nice <= 19:
        raise ConfigError(f"--nice must be 0 to 19, got {args.nice}")
    result = simulate_study(
        study,
        args.participants,
        sessions_root=args.sessions,
        jobs=args.jobs,
        nice=args.nice,
        spare_loop_cpu=args.spare_loop_cpu,
        scheduler=args.scheduler,
        scheduler_timeout_s=args.scheduler_timeout,
    )
    print(result.folder)
    print(
        f"{args.participants} simulated participants, {len(result.logs)} trial logs in"
        f" {result.wall_s:.1f} s with {result.jobs} job(s)",
        file=sys.stderr,
    )
    if args.no_summary:
        return 0
    summary = summarize_study(result.folder, jobs=args.jobs)
    print(format_stats(summary.stats))
    return 0


def cmd_study_summary(args) -> int:
    from hitl_app.study.summary import format_stats, summarize_study

    compare = None
    if args.compare:
        parts = [p for p in args.compare.split(",") if p]
        if len(parts) != 2:
            raise ConfigError(f"--compare takes A,B (two condition names), got {args.compare!r}")
        compare = (parts[0], parts[1])
    summary = summarize_study(
        args.dir,
        include_pilots=args.include_pilots,
        compare=compare,
        jobs=args.jobs,
        figure=not args.no_figure,
    )
    if args.json:
        print(json.dumps(summary.stats, indent=2))
    else:
        print(format_stats(summary.stats))
        print("written: " + ", ".join(str(p) for p in summary.files))
    return 0


def register_study_commands(sub) -> None:
    """Add the ``study`` subcommands to the ``hitl-app`` parser."""
    p = sub.add_parser("study", help="run, simulate and analyse studies")
    ssub = p.add_subparsers(dest="study_command", required=True)

    q = ssub.add_parser("list", help="the built-in studies")
    q.set_defaults(func=cmd_study_list)

    def study_args(q: argparse.ArgumentParser) -> None:
        q.add_argument("study", help="a built-in study name or a study file (TOML/JSON)")
        q.add_argument(
            "--sessions",
            type=Path,
            default=Path("sessions"),
            help="root of the study folders (default: sessions/)",
        )

    q = ssub.add_parser("plan", help="the next (or a resumed) participant's steps")
    study_args(q)
    q.add_argument("--participant", help="participant id (default: a new one)")
    q.add_argument("--pilot", action="store_true", help="a pilot participant")
    q.add_argument("--json", action="store_true", help="print JSON")
    q.set_defaults(func=cmd_study_plan)

    q = ssub.add_parser("status", help="participants, progress and balance of a study folder")
    q.add_argument(
        "study",
        help="a study folder (sessions/<study id>, as `study summary` takes it), or a built-in"
        " study name or study file (its folder under --sessions)",
    )
    q.add_argument(
        "--sessions",
        type=Path,
        default=Path("sessions"),
        help="root of the study folders, for a study name or file (default: sessions/)",
    )
    q.set_defaults(func=cmd_study_status)

    q = ssub.add_parser("simulate", help="simulated participants through the study, in parallel")
    study_args(q)
    q.add_argument("--participants", type=int, required=True, help="number of participants")
    q.add_argument("--jobs", type=int, help="worker processes (default: all cores)")
    q.add_argument("--seed", type=int, help="study seed (default: the study's)")
    q.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on a Dask cluster (tcp://host:8786; the folder must be shared); default: here",
    )
    add_scheduler_timeout(q)
    q.add_argument("--no-summary", action="store_true", help="only write the logs")
    q.add_argument(
        "--nice", type=int, default=10, help="niceness of the worker processes (default 10)"
    )
    q.add_argument(
        "--spare-loop-cpu",
        action="store_true",
        help="keep the workers off the CPU a live session's loop runs on (the last one)",
    )
    q.set_defaults(func=cmd_study_simulate)

    q = ssub.add_parser("summary", help="trials.csv, stats.json, comparison.png of a study folder")
    q.add_argument("dir", type=Path, help="the study folder, sessions/<study-id>")
    q.add_argument("--include-pilots", action="store_true", help="count pilots in the statistics")
    q.add_argument("--compare", help="A,B: the conditions compared as A - B")
    q.add_argument("--jobs", type=int, help="reader processes (default: all cores)")
    q.add_argument("--no-figure", action="store_true", help="skip comparison.png")
    q.add_argument("--json", action="store_true", help="print stats.json")
    q.set_defaults(func=cmd_study_summary)
