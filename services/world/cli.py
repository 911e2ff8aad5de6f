"""`slearn world`: a World actor over Zenoh; `slearn world render` writes pictures.

``slearn world [zenoh flags] [--world NAME]`` runs one World as a Zenoh actor (the services
issue); ``slearn world render ...`` writes PNG frames of an episode (the paper's Fig. 3) and
a picture of a state's channels.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util

ACTOR = "slearn.services.world.actor"
RENDER = "slearn.services.world.render"


def add_arguments(parser) -> None:
    if importlib.util.find_spec(ACTOR):
        importlib.import_module(ACTOR).add_arguments(parser)
    sub = parser.add_subparsers(dest="world_command", metavar="{render}")
    if importlib.util.find_spec(RENDER):
        render = importlib.import_module(RENDER)
        p = sub.add_parser("render", help=render.__doc__.strip().splitlines()[0], description=render.__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        render.add_arguments(p)


def main(args) -> int:
    if getattr(args, "world_command", None) == "render":
        return importlib.import_module(RENDER).main(args)
    if not importlib.util.find_spec(ACTOR):
        raise SystemExit("the World actor is not built yet; try `slearn world render`")
    return importlib.import_module(ACTOR).main(args)
