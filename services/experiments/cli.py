"""`slearn experiment NAME`: the paper's experiments and ours, each a seeded, budgeted command.

Every experiment writes ``result.json`` (its figures, the seed, the command, the budget and
the commit) and a PNG plot into its run folder (``--out``, default
``runs/experiment-NAME-<time>``), plus the metrics of every learning run in a subfolder.
The full budgets run the paper's arm world and finish within 40 minutes on a 2-core
machine (``--minutes`` caps the wall time: runs stop early rather than overrun, and say so);
``--quick`` runs a small budget, mostly on the fast planar world, in under a minute.

    slearn experiment fig4                     # the paper's Fig. 4 on the arm world
    slearn experiment baseline --quick --seed 3
    slearn experiment pooling --moves 30000 --out runs/pool

See docs/results.md for what each one showed.
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from slearn.services.experiments.common import Context

EXPERIMENTS = {
    "fig4": "slearn.services.experiments.fig4",
    "baseline": "slearn.services.experiments.baseline",
    "rematch": "slearn.services.experiments.rematch",
    "pooling": "slearn.services.experiments.pooling",
    "pooling-sim": "slearn.services.experiments.pooling_sim",
    "changing-goals": "slearn.services.experiments.changing_goals",
    "robustness": "slearn.services.experiments.robustness",
    "daisy-chain": "slearn.services.experiments.daisy_chain",
    "avoid-failures": "slearn.services.experiments.avoid_failures",
    "peers": "slearn.services.experiments.peers",
}
FULL_MINUTES = 38.0
"""Wall-clock cap of a full command: each ends within 40 minutes, 2 of them left for set-up and plots."""
QUICK_MINUTES = 3.0


def _module(name: str):
    return importlib.import_module(EXPERIMENTS[name])


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="experiment", metavar="NAME")
    sub.required = True
    for name in EXPERIMENTS:
        mod = _module(name)
        doc = (mod.__doc__ or "").strip()
        sp = sub.add_parser(name, help=doc.splitlines()[0] if doc else name, description=doc,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        sp.add_argument("--quick", action="store_true", help="the small budget the tests run (under a minute)")
        sp.add_argument("--seed", type=int, default=0, help="seed of worlds and learners (default: 0)")
        sp.add_argument("--moves", type=int, help=f"moves per learning run (default: {mod.FULL['moves']:,}; "
                                                  f"--quick: {mod.QUICK['moves']:,})")
        sp.add_argument("--world", choices=("arm", "planar"),
                        help=f"World (default: {mod.FULL['world']}; --quick: {mod.QUICK['world']})")
        sp.add_argument("--minutes", type=float,
                        help=f"wall-clock cap (default: {FULL_MINUTES:g}; --quick: {QUICK_MINUTES:g})")
        sp.add_argument("--out", help="run folder (default: runs/experiment-NAME-<time>)")
        sp.add_argument("--quiet", action="store_true", help="no progress lines")
        if hasattr(mod, "add_arguments"):
            mod.add_arguments(sp)


def command_line(args) -> str:
    """The command that reproduces this run (as the docs quote it)."""
    parts = ["slearn", "experiment", args.experiment]
    if args.quick:
        parts.append("--quick")
    parts += ["--seed", str(args.seed)]
    for flag in ("moves", "world", "minutes", "out"):
        value = getattr(args, flag, None)
        if value is not None:
            parts += [f"--{flag}", str(value)]
    mod = _module(args.experiment)
    for action in getattr(mod, "EXTRA_FLAGS", ()):
        value = getattr(args, action, None)
        if value is not None:
            text = ",".join(map(str, value)) if isinstance(value, list) else str(value)  # as the flag takes it
            parts += [f"--{action.replace('_', '-')}", text]
    return " ".join(parts)


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


def main(args) -> int:
    mod = _module(args.experiment)
    params = dict(mod.QUICK if args.quick else mod.FULL)
    if args.moves is not None:
        params["moves"] = args.moves
    if args.world is not None:
        params["world"] = args.world
    out = Path(args.out or f"runs/experiment-{args.experiment}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    minutes = args.minutes if args.minutes is not None else (QUICK_MINUTES if args.quick else FULL_MINUTES)
    ctx = Context(name=args.experiment, seed=args.seed, quick=args.quick, out=out, params=params,
                  minutes=minutes, command=command_line(args), quiet=args.quiet, args=args)
    started, commit = time.strftime("%Y-%m-%dT%H:%M:%S"), _commit()  # the code that runs, read before it runs
    ctx.log(f"{ctx.command}: budget {params}")
    results = mod.run(ctx)
    doc = {
        "experiment": args.experiment,
        "command": ctx.command,
        "seed": args.seed,
        "quick": args.quick,
        "budget": params,
        "minutes_cap": minutes,
        "started": started,
        "seconds": round(time.monotonic() - ctx.t0, 1),
        "commit": commit,
        "python": sys.version.split()[0],
        "results": results,
    }
    (out / "result.json").write_text(json.dumps(doc, indent=1, default=_json_default))
    print(f"{args.experiment}: {results.get('headline', '')}")
    print(f"run folder: {out} (result.json, {args.experiment}.png)")
    return 0
