"""The ``slearn`` command line: one subcommand per service, tool, benchmark and experiment.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``main(args) -> int`` and whose docstring's first line is the command's help. Modules are
imported only when their command is used or its ``--help`` is asked for, so ``slearn``
starts fast and a module's heavy imports (PyBullet, numba) stay out of unrelated commands.
"""

from __future__ import annotations

import argparse
import faulthandler
import importlib
import io
import logging
import os
import signal
import sys

import zenoh

# name -> module, or name -> {sub-name: module} for command groups.
COMMANDS: dict[str, object] = {
    "learn": "slearn.services.runner_serial",
    "up": "slearn.services.runner_parallel",
    "router": "slearn.services.router.router",
    "engine": "slearn.services.engine.service",
    "planner": "slearn.services.planner.service",
    "world": "slearn.services.world.cli",
    "status": "slearn.services.client.status",
    "query": "slearn.services.client.query",
    "bench": {
        "match": "slearn.services.bench.match",
        "world": "slearn.services.bench.world",
        "pipeline": "slearn.services.bench.pipeline",
        "faults": "slearn.services.bench.faults",
        "sensors": "slearn.services.bench.sensors",
        "trace": "slearn.services.bench.trace",
        "ingest": "slearn.services.bench.ingest",
    },
    "experiment": "slearn.services.experiments.cli",
    "settings": "slearn.services.settings",
}

# Short help per command, so `slearn --help` needs no imports.
HELP = {
    "learn": "run Engine, Planner and one World in one process (fast, exact experiments)",
    "up": "start router, engine, planner(s) and N worlds as separate processes",
    "router": "an embedded Zenoh router (a zenoh session in router mode)",
    "engine": "the S-Learning Engine: the one shared weighted sequence library",
    "planner": "Planner + Agent for one or more worlds",
    "world": "a World actor over Zenoh (or `world render` for pictures)",
    "status": "live workers and the engine's stats",
    "query": "match a state against the library, or dump it",
    "bench": "benchmarks (match, world, pipeline, faults, sensors, trace, ingest)",
    "match": "match latency against library size: index against brute force",
    "pipeline": "moves/s over Zenoh against one process; workers; engine capacity",
    "ingest": "the Engine's ingest on recorded arm episodes, in one process",
    "trace": "a World or Planner service that times its part of every move (for bench pipeline)",
    "faults": "eleven faults on real services: nothing acknowledged lost or corrupted (about 7 min)",
    "sensors": "Eq. 1's similarity of arm states the task must tell apart, per sensor choice",
    "experiment": "the paper's experiments and ours (Fig. 4, baseline, pooling, ...)",
    "settings": "print every setting with its default (deploy/slearn.toml)",
}


def _load(module: str):
    return importlib.import_module(module)


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slearn", description="S-Learning as a distributed actor-learner service over Zenoh."
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    wanted = [a for a in argv if not a.startswith("-")]
    for name, target in COMMANDS.items():
        if isinstance(target, dict):
            group = sub.add_parser(name, help=HELP.get(name), description=HELP.get(name))
            gsub = group.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
            gsub.required = True
            for sname, module in target.items():
                _add(gsub, sname, module, load=wanted[:2] == [name, sname])
        else:
            _add(sub, name, target, load=wanted[:1] == [name])
    return parser


def _add(sub, name: str, module: str, load: bool) -> None:
    help_ = HELP.get(name)
    p = sub.add_parser(name, help=help_, description=help_)
    p.set_defaults(_module=module)
    if load:
        mod = _load(module)
        if mod.__doc__:
            p.description = mod.__doc__.strip()
            p.formatter_class = argparse.RawDescriptionHelpFormatter
        mod.add_arguments(p)


def zenoh_log_to_stderr() -> None:
    """Send Zenoh's own log to stderr, where ours goes, and keep stdout for the output.

    Zenoh's log (Rust's) writes to file descriptor 1, and zenoh-python cannot be told
    otherwise, so an error it logs (a query's subscriber logged one under load) would land in
    the middle of a ``--json`` line or a query's answer. So descriptor 1 becomes a copy of
    stderr, and ``sys.stdout`` writes to a copy of the stdout this process was given. A child
    process gets its own stdout from its ``Popen`` (every one here does), not descriptor 1.
    """
    try:
        out = os.dup(1)
    except OSError:
        return  # no stdout at all: nothing to keep apart
    old = sys.stdout
    if old is not None:
        old.flush()
    os.dup2(2, 1)
    line = old is None or old.line_buffering or getattr(old, "write_through", False)
    sys.stdout = os.fdopen(out, "w", buffering=1 if line else -1,
                           encoding=getattr(old, "encoding", None), errors=getattr(old, "errors", None))


def main(argv: list[str] | None = None) -> int:
    # Zenoh's own log (RUST_LOG, else errors only), first, as zenoh-python's examples do:
    # every slearn process, services and tools alike, starts here (a call with ``argv`` runs
    # inside another program, whose descriptors are its own).
    if argv is None:
        zenoh_log_to_stderr()
    zenoh.init_log_from_env_or("error")
    try:  # `kill -USR1 <pid>`: every thread's stack into the log
        faulthandler.register(signal.SIGUSR1)
    except (AttributeError, ValueError, io.UnsupportedOperation):
        pass  # no stderr file to write to (main() called in a process whose stderr is captured)

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose + 1, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return int(_load(args._module).main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
