"""`slearn learn`: Engine, Planner + Agent and one World in one process.

The serial runner of the system (Sample Factory's ``runner_serial``): the same classes the
services use, wired by function calls instead of Zenoh, for fast tests and exact
experiments. Every move is one step of :class:`~slearn.shared.control.Control`, the same
step the Planner service takes on each state message: the Planner picks a command, the World
executes it, the Agent judges the goal, the curriculum updates p (Eq. 2); at the end of each
task the Engine's library ingests the episode. It prints a live progress line and writes ``metrics.jsonl``
and the paper's Fig. 4 (``progress.png``) into the run folder.

    slearn learn --world planar --moves 20000 --seed 1
    slearn learn --world arm --learner qlearn --moves 5000 --out runs/q
    slearn learn --world gym:FrozenLake-v1 --learner ppo      # needs the [baselines] extra
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from slearn.services.common import heap
from slearn.services.world import WORLDS, world_name
from slearn.shared import config as configfile
from slearn.shared.agent import Agent
from slearn.shared.control import Control, Step
from slearn.shared.curriculum import Curriculum, CurriculumConfig
from slearn.shared.curriculum_env import curriculum_for
from slearn.shared.goals import flag_goal
from slearn.shared.library import LibraryConfig, SequenceLibrary
from slearn.shared.metrics import MetricsLog, ProgressPrinter, plot_progress
from slearn.shared.planner import Planner, PlannerConfig
from slearn.shared.qlearning import QConfig, QLearner, RandomLearner

log = logging.getLogger("slearn.learn")
LEARNERS = ("slearn", "qlearn", "random", "ppo", "a2c")
SB3_LEARNERS = ("ppo", "a2c")
"""Stable-Baselines3's learners (``services/baselines.py``, the optional extra)."""


@dataclass
class LearnConfig:
    """One in-process learning run."""

    world: str = "planar"
    """The World by name (``arm``: the paper's PyBullet arm; ``planar``: the fast test world;
    ``grid1d``: BECCA's 1-D grid task; ``gym:<id>``: a Gymnasium task)."""
    learner: str = "slearn"
    """``slearn`` (S-Learning), ``qlearn`` (the tabular Q-learning baseline), ``random``, or
    Stable-Baselines3's ``ppo`` or ``a2c`` (the ``baselines`` extra)."""
    moves: int = 20000
    seed: int = 0
    log_every: int = 500
    """Moves between two metrics records."""
    library: LibraryConfig = field(default_factory=LibraryConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    qlearn: QConfig = field(default_factory=QConfig)
    world_config: dict = field(default_factory=dict)


def make_learner(kind: str, world, agent: Agent, library: SequenceLibrary | None, cfg: LearnConfig, seed, worker=""):
    if kind == "slearn":
        return Planner(library, agent, world.n_actuators, world.n_magnitudes, cfg.planner, seed=seed, worker=worker,
                       combine=getattr(world, "combine", None))
    if kind == "qlearn":
        return QLearner(agent, world.n_actuators, world.n_magnitudes, cfg.qlearn, seed=seed)
    if kind == "random":
        return RandomLearner(agent, world.n_actuators, world.n_magnitudes, seed=seed)
    if kind in SB3_LEARNERS:
        from slearn.services.baselines import Sb3Learner

        return Sb3Learner(kind, world, agent, seed=seed)
    raise ValueError(f"unknown learner {kind!r}; known: {LEARNERS}")


def episode_moves(world, control: Control, reset_info: dict | None = None) -> Iterator[Step]:
    """One task attempt move by move: from a reset, the control step after each move.

    The last step yielded ends the episode. A runner that interleaves several Worlds (the
    lockstep pool of ``slearn experiment pooling-sim``) advances each by one ``next``.
    ``reset_info``, when given, gets the reset's info (the arm's ``start_fraction``).
    """
    obs, info = world.reset(options={"progress": control.curriculum.p})
    if reset_info is not None:
        reset_info.update(info)
    step = control.step(world.layout.from_dense(obs), 0)
    move = 0
    while not step.ended:
        obs, _, terminated, truncated, _ = world.step(step.command)
        move += 1
        step = control.step(world.layout.from_dense(obs), move, terminated, truncated)
        yield step


def run_episode(world, control: Control, on_move: Callable[[bool], None] | None = None,
                reset_info: dict | None = None) -> Step:
    """One task attempt, from a reset to the control step that ends it (which it returns).

    ``on_move`` hears, after every move, whether it reached the goals; ``reset_info`` as in
    :func:`episode_moves`.
    """
    for step in episode_moves(world, control, reset_info):
        if on_move:
            on_move(step.reached)
    return step


class StartTally:
    """Task attempts and successes by where along the start path each began (the World's
    ``start_fraction``, in ``bins`` equal bins of [0, 1]): over the whole run, and over its
    last ``window`` moves. Where the successes stop is what caps p under Eq. 2. Over the
    window it also counts the attempts whose first move came from a plan (the start state
    matched the library) and how many of those succeeded: whether a far start fails for want
    of a match or with one."""

    def __init__(self, bins: int = 10, window: int = 100_000):
        self.bins, self.window = bins, window
        self.attempts, self.successes = np.zeros(bins, np.int64), np.zeros(bins, np.int64)
        self._recent: deque[tuple[int, int, bool, bool]] = deque()  # (moves at its end, bin, success, planned)

    def add(self, fraction: float, success: bool, moves: int, planned: bool = False) -> None:
        b = min(self.bins - 1, max(0, int(fraction * self.bins)))
        self.attempts[b] += 1
        self.successes[b] += success
        self._recent.append((moves, b, success, planned))
        while self._recent[0][0] <= moves - self.window:
            self._recent.popleft()

    def summary(self) -> dict[str, Any] | None:
        if not self.attempts.any():
            return None
        recent = np.zeros((4, self.bins), np.int64)  # attempts, successes, planned, planned successes
        for _, b, ok, planned in self._recent:
            recent[:, b] += (1, ok, planned, ok and planned)
        return {"bins": [round(k / self.bins, 3) for k in range(self.bins + 1)],
                "attempts": self.attempts.tolist(), "successes": self.successes.tolist(),
                "window_moves": self.window, "window_attempts": recent[0].tolist(), "window_successes": recent[1].tolist(),
                "window_planned": recent[2].tolist(), "window_planned_successes": recent[3].tolist()}


class SerialRunner:
    """Runs one learner on one World for a move budget, logging the run's figures."""

    def __init__(self, cfg: LearnConfig, out: str | Path | None = None, printer: ProgressPrinter | None = None,
                 library: SequenceLibrary | None = None, curriculum: Curriculum | None = None, worker: str = ""):
        """``library`` and ``curriculum``, when given, are shared with other runners (a pool of
        Worlds learning from one library and one curriculum); ``worker`` names this World in
        the sequences it contributes."""
        from slearn.services.world import make_world

        self.cfg = cfg
        self.world = make_world(cfg.world, seed=cfg.seed, **cfg.world_config)
        self.agent = Agent(flag_goal(self.world.layout.offset("goal")))
        if library is None and cfg.learner == "slearn":
            library = SequenceLibrary(self.world.layout.size, cfg.library)
        self.library = library
        self.learner = make_learner(cfg.learner, self.world, self.agent, self.library, cfg, seed=cfg.seed + 1,
                                    worker=worker)
        self.curriculum = curriculum if curriculum is not None else curriculum_for(self.world, cfg.curriculum)
        self.control = Control(self.learner, self.curriculum)
        self.out = Path(out) if out else None
        self.metrics = MetricsLog(self.out / "metrics.jsonl" if self.out else None)
        self.printer = printer or ProgressPrinter(quiet=True)
        self.started: float | None = None
        """``perf_counter`` at the start of :meth:`run`: every row's seconds and moves/s count from it."""
        self.first_reach: dict[int, int] = {}
        self.starts = StartTally()

    @property
    def moves(self) -> int:
        return self.control.moves

    @property
    def episodes(self) -> int:
        return self.control.episodes

    @property
    def successes(self) -> int:
        return self.control.successes

    def record(self) -> dict[str, Any]:
        """Write one metrics row (the run's figures so far) and return it."""
        elapsed = max(time.perf_counter() - self.started, 1e-9)
        row = {
            "moves": self.moves,
            "seconds": round(elapsed, 3),
            "moves_per_s": self.moves / elapsed,
            "p": self.curriculum.p,
            "success_rate": self.curriculum.success_rate,
            "episodes": self.episodes,
            "successes": self.successes,
        }
        if self.library is not None:
            row["library"] = len(self.library)
            row["states"] = self.library.n_states
        elif isinstance(self.learner, QLearner):
            row["qtable"] = self.learner.table_size
        self.metrics.write(row)
        return row

    def run(self, moves: int | None = None, stop: Callable[[], bool] | None = None) -> dict[str, Any]:
        budget = self.cfg.moves if moves is None else moves
        self.started = time.perf_counter()
        next_log = self.cfg.log_every
        self.record()
        with heap.kept():
            while self.moves < budget and not (stop and stop()):
                heap.tick()
                reset_info: dict[str, Any] = {}
                step = run_episode(self.world, self.control, reset_info=reset_info)
                self.mark_progress()
                if "start_fraction" in reset_info:
                    planned = step.episode is not None and any(po.start == 0 for po in step.episode.plans)
                    self.starts.add(float(reset_info["start_fraction"]), step.reached, self.moves, planned)
                if step.episode is not None and self.library is not None:
                    self.library.ingest(step.episode)
                if self.moves >= next_log:
                    next_log += self.cfg.log_every
                    self.printer(self.record())
        final = self.record()
        self.printer(final, force=True)
        return self.summary(final)

    def mark_progress(self) -> None:
        """Note the moves at which p first reaches 25, 50, 75 and 100."""
        for mark in (25, 50, 75, 100):
            if mark not in self.first_reach and self.curriculum.p >= mark:
                self.first_reach[mark] = self.moves

    def summary(self, final: dict[str, Any]) -> dict[str, Any]:
        out = {**final, "learner": self.cfg.learner, "world": self.cfg.world, "seed": self.cfg.seed,
               "first_reach": {str(k): v for k, v in self.first_reach.items()},
               "max_p": max(r["p"] for r in self.metrics.rows), "by_start_fraction": self.starts.summary()}
        counts = getattr(self.world, "counts", {})
        if "goals" in counts:  # the arm world's check of its goal flag (docs/world.md)
            out["grasps"] = {"goals": counts["goals"], "on_block": counts["goals_on_block"]}
        if self.library is not None:
            out["library_stats"] = self.library.stats()
            out["plans_found"] = self.learner.plans_found
            out["explored"] = self.learner.explored
            out["off_track"] = self.learner.off_track
            out["guessed"] = self.learner.guessed
        return out

    def close(self) -> None:
        self.metrics.close()
        self.world.close()


def make_runner(cfg: LearnConfig, out: str | Path | None = None, printer: ProgressPrinter | None = None) -> SerialRunner:
    """The runner for ``cfg.learner``: SB3's learners run their own loop (``Sb3Runner``)."""
    if cfg.learner in SB3_LEARNERS:
        from slearn.services.baselines import Sb3Runner

        return Sb3Runner(cfg, out, printer)
    return SerialRunner(cfg, out, printer)


def config_from_args(args) -> LearnConfig:
    data = configfile.load(getattr(args, "settings", None))
    # [engine] configures the Engine service (storage, catch-up); in one process it has no use.
    configfile.check_sections(data, {"learn", "library", "planner", "curriculum", "qlearn", "world", "engine"})
    cfg = configfile.build(LearnConfig, data.get("learn"), "learn")
    cfg.library = configfile.build(LibraryConfig, data.get("library"), "library")
    cfg.planner = configfile.build(PlannerConfig, data.get("planner"), "planner")
    cfg.curriculum = configfile.build(CurriculumConfig, data.get("curriculum"), "curriculum")
    cfg.qlearn = configfile.build(QConfig, data.get("qlearn"), "qlearn")
    cfg.world_config = dict(data.get("world", {}))
    for name in ("world", "learner", "moves", "seed"):
        if getattr(args, name, None) is not None:
            setattr(cfg, name, getattr(args, name))
    if getattr(args, "rematch", False):
        cfg.planner.rematch = True
    return cfg


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--world", type=world_name, metavar="WORLD",
                   help=f"World to learn in: {', '.join(WORLDS)} or gym:<gymnasium id> (default: planar)")
    p.add_argument("--learner", choices=LEARNERS, help="learner (default: slearn)")
    p.add_argument("--moves", type=int, help="move budget (default: 20000)")
    p.add_argument("--seed", type=int, help="seed (default: 0)")
    p.add_argument("--rematch", action="store_true", help="re-match at every move instead of executing plans")
    p.add_argument("--settings", help="TOML settings file (see deploy/slearn.toml for every default)")
    p.add_argument("--out", help="run folder (default: runs/learn-<world>-<learner>-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def main(args) -> int:
    cfg = config_from_args(args)
    out = Path(args.out or f"runs/learn-{cfg.world}-{cfg.learner}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2, default=str))
    runner = make_runner(cfg, out, ProgressPrinter(quiet=args.quiet))
    # Ctrl-C (or SIGTERM) ends the run at the next task boundary, as the services stop: an
    # interrupt raised in the middle of a move or of the library's ingest could leave either
    # half done. The figures so far are timed from the run's start.
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        summary = runner.run(stop=stop.is_set)
    finally:
        runner.close()
    plot_progress({cfg.learner: runner.metrics.rows}, out / "progress.png",
                  title=f"Progress p against moves: {cfg.learner} on {cfg.world}")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
    print(f"run folder: {out}  (metrics.jsonl, progress.png, summary.json)")
    return 0


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))
