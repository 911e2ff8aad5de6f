"""`slearn settings`: print every setting with its default and meaning, as TOML.

The file it prints is deploy/slearn.toml (a test keeps the two equal). Copy it, change what
you need, and pass it with ``--settings FILE`` to `slearn learn`, `engine`, `planner`,
`world` or `up`; unknown sections or keys are refused.
"""

from __future__ import annotations

HEADER = """\
# slearn settings: every default, equal to the paper's numbers where the paper gives one.
# Made by `slearn settings`; pass a copy with --settings FILE. Sections: [library] (the
# S-Learning Engine's sequence library), [planner] (Planner), [curriculum] (Eq. 2),
# [qlearn] (the baseline), [engine] (the Engine service), [world] (the arm World)."""


def sections() -> dict:
    from slearn.services.engine.engine import EngineConfig
    from slearn.services.world.arm import ArmConfig
    from slearn.shared.curriculum import CurriculumConfig
    from slearn.shared.library import LibraryConfig
    from slearn.shared.planner import PlannerConfig
    from slearn.shared.qlearning import QConfig

    return {"library": LibraryConfig, "planner": PlannerConfig, "curriculum": CurriculumConfig,
            "qlearn": QConfig, "engine": EngineConfig, "world": ArmConfig}


def render() -> str:
    from slearn.shared.config import defaults_toml

    return defaults_toml(sections(), HEADER)


def add_arguments(p) -> None:
    p.add_argument("--out", help="write to this file instead of printing")


def main(args) -> int:
    text = render()
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    else:
        print(text, end="")
    return 0
