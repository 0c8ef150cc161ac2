"""``hitl-app``: the command line. Thin: parse, load config, call one function, report.

Every expected failure (a bad config, a foreign log file, a missing file) is one line on
stderr and exit code 2; nothing the user typed produces a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

from hitl_app.errors import HitlError

EXIT_USAGE = 2


def _fmt(v, digits: int = 4) -> str:
    return "[" + ", ".join(f"{x:.{digits}g}" for x in v) + "]"


def _load(args) -> object:
    from hitl_app.config import apply_overrides, load_config, load_preset

    cfg = load_config(args.config) if getattr(args, "config", None) else load_preset(args.preset)
    return apply_overrides(cfg, getattr(args, "set", None) or [])


# --------------------------------------------------------------------------- design
def cmd_design(args) -> int:
    import numpy as np

    from hitl_app.games import design_automation, solve_nash

    cfg = _load(args)
    g = cfg.game.matrices()
    Q_h = np.diag(cfg.human.Q_h)
    R_hh = np.array([[cfg.human.R_hh]])
    d = design_automation(g["A"], g["B"], Q_h, R_hh, g["Q_g"], g["R_g"], X0=g["X0"])
    out = {
        "preset": args.preset if not getattr(args, "config", None) else str(args.config),
        "X0": "x0 x0'" if cfg.game.x0 is not None else "identity",
        "x0": cfg.game.x0,
        "Q_h": cfg.human.Q_h,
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
        sol = solve_nash(g["A"], g["B"], [np.diag(ch.Q_h), d.Q_a], [R_hh, np.eye(1)], K0=d.nash)
        changes.append({"t_s": ch.t_s, "Q_h": ch.Q_h, "K_h": sol.K[0].ravel().tolist()})
    out["after_changes_with_this_automation"] = changes
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(
        f"Offline design of the automation for {out['preset']} (J_g = trace(P_g X0), X0 = {out['X0']})"
    )
    print(f"  human     Q_h = diag{_fmt(cfg.human.Q_h)}, R_hh = {cfg.human.R_hh:g}")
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
    from hitl_app.bench import as_json, format_report, run_benchmarks

    groups = [g for g in (args.only or "").split(",") if g]
    try:
        results = run_benchmarks(groups or None, quick=args.quick)
    except ValueError as err:
        raise HitlError(str(err)) from None
    if args.json:
        print(json.dumps(as_json(results), indent=2))
    else:
        print(format_report(results))
    return 0


# --------------------------------------------------------------------------- parser
def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper", help="built-in preset (default: paper)")
    p.add_argument("--config", type=Path, help="a TOML or JSON config file instead of a preset")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a setting, e.g. controller.forgetting=0.99 (repeatable)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hitl-app",
        description="Human-in-the-loop studies of adaptive shared control (LQ differential games)",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("design", help="print the offline design of the automation")
    _add_config_args(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("bench", help="benchmarks with baselines side by side")
    p.add_argument("--only", help="comma-separated groups (default: all)")
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_bench)

    for register in EXTRA_COMMANDS:
        register(sub)
    return parser


EXTRA_COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = []


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except HitlError as err:
        msg = str(err).strip().replace("\n", "; ")
        print(f"hitl-app {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
    except FileNotFoundError as err:
        print(f"hitl-app {args.command}: error: {err.filename}: no such file", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"hitl-app {args.command}: interrupted", file=sys.stderr)
        return 130
