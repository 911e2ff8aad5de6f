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
    slearn experiment fig4 --seeds 0-4 --jobs 2 --settings my.toml

``--seeds`` runs one child command per seed and summarises them
(:mod:`slearn.services.experiments.seeds`); ``--settings FILE`` is a settings file as
`slearn learn --settings` takes it (``slearn settings`` prints every default).
See docs/results.md for what each one showed.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
import tomllib
from pathlib import Path

from slearn.services.experiments import seeds as multi
from slearn.services.experiments.common import Context, commit, json_default
from slearn.shared import config as configfile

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
    "ablation": "slearn.services.experiments.ablation",
    "frontier": "slearn.services.experiments.frontier",
}
FULL_MINUTES = 38.0
"""Wall-clock cap of a full command: each ends within 40 minutes, 2 of them left for set-up and plots."""
QUICK_MINUTES = 3.0


def _module(name: str):
    return importlib.import_module(EXPERIMENTS[name])


def _seed_list(text: str) -> list[int]:
    try:
        return multi.parse_seeds(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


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
        sp.add_argument("--seeds", type=_seed_list, metavar="LIST",
                        help="several seeds, e.g. 0,1,2 or 0-4: one child command per seed, then median and range")
        sp.add_argument("--jobs", type=int, help="with --seeds: children at a time (default: the number of CPUs)")
        sp.add_argument("--resume", action="store_true",
                        help="with --seeds: keep every seed whose folder holds a finished run of the same "
                             "experiment, seed, budget and settings (an interrupted command goes on)")
        sp.add_argument("--moves", type=int, help=f"moves per learning run (default: {mod.FULL['moves']:,}; "
                                                  f"--quick: {mod.QUICK['moves']:,})")
        sp.add_argument("--world", choices=("arm", "planar"),
                        help=f"World (default: {mod.FULL['world']}; --quick: {mod.QUICK['world']})")
        sp.add_argument("--minutes", type=float,
                        help=f"wall-clock cap (default: {FULL_MINUTES:g}; --quick: {QUICK_MINUTES:g}); "
                             f"with --seeds, of each seed's command")
        sp.add_argument("--settings", metavar="FILE",
                        help="TOML settings: [library], [planner], [curriculum], [qlearn], [world] (the arm's), "
                             "as `slearn learn --settings`; every run starts from them")
        sp.add_argument("--out", help="run folder (default: runs/experiment-NAME-<time>)")
        sp.add_argument("--quiet", action="store_true", help="no progress lines")
        if hasattr(mod, "add_arguments"):
            mod.add_arguments(sp)


def flags(args) -> list[str]:
    """The command line's flags other than the seed(s), ``--jobs``, ``--out`` and ``--quiet``:
    what every seed's command of a multi-seed run shares."""
    parts = ["--quick"] if args.quick else []
    extra = getattr(_module(args.experiment), "EXTRA_FLAGS", ())
    for name in ("moves", "world", "minutes", "settings", *extra):
        value = getattr(args, name, None)
        if value is None or value is False:
            continue
        parts.append(f"--{name.replace('_', '-')}")
        if isinstance(value, dict):
            parts.append(",".join(f"{k}={v}" for k, v in value.items()))
        elif value is not True:
            parts.append(",".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value))
    return parts


def command_line(args) -> str:
    """The command that reproduces this run (as the docs quote it)."""
    parts = ["slearn", "experiment", args.experiment] + (["--quick"] if args.quick else [])
    if args.seeds and len(args.seeds) > 1:
        parts += ["--seeds", ",".join(map(str, args.seeds))] + (["--jobs", str(args.jobs)] if args.jobs else [])
    else:
        parts += ["--seed", str(args.seed)]
    parts += [f for f in flags(args) if f != "--quick"]
    return " ".join(parts + (["--out", str(args.out)] if args.out else []))


def load_settings(path: str | None) -> tuple[object, dict]:
    """The settings file as the LearnConfig every run starts from, and its values (for the record)."""
    from slearn.services.runner_serial import config_from_args

    try:
        data = configfile.load(path)
        if "learn" in data:
            raise ValueError("[learn] is not for experiments: they set world, moves and seed from their flags")
        return config_from_args(argparse.Namespace(settings=path)), data
    except (OSError, ValueError, TypeError, tomllib.TOMLDecodeError) as e:
        raise SystemExit(f"--settings {path}: {e}") from None


def main(args) -> int:
    mod = _module(args.experiment)
    params = dict(mod.QUICK if args.quick else mod.FULL)
    if args.moves is not None:
        params["moves"] = args.moves
    if args.world is not None:
        params["world"] = args.world
    minutes = args.minutes if args.minutes is not None else (QUICK_MINUTES if args.quick else FULL_MINUTES)
    settings, values = load_settings(args.settings)
    record = {"budget": params, "minutes_cap": minutes}
    if args.settings:
        record["settings"] = {"file": args.settings, "values": values}
    if args.seeds and len(args.seeds) > 1:
        return multi.main(args, mod, flags(args), command_line(args), record)
    if args.seeds:
        args.seed = args.seeds[0]
    out = Path(args.out or f"runs/experiment-{args.experiment}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(name=args.experiment, seed=args.seed, quick=args.quick, out=out, params=params,
                  minutes=minutes, command=command_line(args), quiet=args.quiet, args=args,
                  settings=settings, settings_file=args.settings)
    started, code = time.strftime("%Y-%m-%dT%H:%M:%S"), commit()  # the code that runs, read before it runs
    ctx.log(f"{ctx.command}: budget {params}")
    results = mod.run(ctx)
    doc = {
        "experiment": args.experiment,
        "command": ctx.command,
        "seed": args.seed,
        "quick": args.quick,
        **record,
        "started": started,
        "seconds": round(time.monotonic() - ctx.t0, 1),
        "commit": code,
        "python": sys.version.split()[0],
        "results": results,
    }
    (out / "result.json").write_text(json.dumps(doc, indent=1, default=json_default))
    print(f"{args.experiment}: {results.get('headline', '')}")
    print(f"run folder: {out} (result.json, {args.experiment}.png)")
    return 0
