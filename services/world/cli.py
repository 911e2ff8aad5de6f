"""`slearn world`: a World actor over Zenoh; `slearn world render` writes pictures.

``slearn world [zenoh flags] [--world NAME]`` runs one World as a Zenoh actor;
``slearn world render ...`` writes PNG frames of an episode (the paper's Fig. 3) and a
picture of a state's channels.
"""

from __future__ import annotations

import argparse

from slearn.services.world import actor, render


def add_arguments(parser) -> None:
    actor.add_arguments(parser)
    sub = parser.add_subparsers(dest="world_command", metavar="{render}")
    p = sub.add_parser("render", help=render.__doc__.strip().splitlines()[0], description=render.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    render.add_arguments(p)


def main(args) -> int:
    if getattr(args, "world_command", None) == "render":
        return render.main(args)
    return actor.main(args)
