"""What the experiments share: their context, seeded training runs, phases at a fixed p, plots.

Training is :class:`slearn.services.runner_serial.SerialRunner` (the same Engine library, Planner,
curriculum and World as `slearn learn`; SB3's PPO and A2C run their own loop on the same World
and Eq. 2, :class:`slearn.services.baselines.Sb3Runner`), one move budget per run and a wall-clock cap so a
command always ends in time (a run cut by the cap says so in the result: ``stopped_early``).
Every run starts from the command's settings (``--settings FILE``, the sections of
`slearn learn --settings`; none: the defaults), and a variant's overrides (a Planner field,
the learner, the World) go on top of them.
A *phase* measures a trained learner at a fixed progress p (Eq. 2 with alpha = 0, so the
start distribution stays put) while it goes on learning, as it would in service: successes,
the move of the first success and the move at which the curriculum's threshold (n_t = 5
successes in the last 100 moves) is met.
"""

from __future__ import annotations

import copy
import dataclasses
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from slearn.services.baselines import EXTRA_HINT, Sb3Learner
from slearn.services.baselines import available as sb3_available
from slearn.services.runner_serial import SB3_LEARNERS, LearnConfig, SerialRunner, make_learner, make_runner, run_episode
from slearn.shared.control import Control
from slearn.shared.curriculum import Curriculum, CurriculumConfig
from slearn.shared.curriculum_env import CurriculumEnv
from slearn.shared.library import SequenceLibrary
from slearn.shared.metrics import ProgressPrinter, save_figure

MARKS = (25, 50, 75, 100)
PAPER_MOVES_TO_100 = 280_000
"""The paper: "The training time required to reach p = 100 for the first time was
approximately 280,000 movements"."""


@dataclass
class Context:
    """One experiment command: its name, seed, budget and run folder."""

    name: str
    seed: int
    quick: bool
    out: Path
    params: dict
    """The budget: FULL or QUICK of the experiment, with the command line's overrides."""
    minutes: float
    """Wall-clock cap of the whole command: runs stop early rather than overrun it."""
    command: str
    quiet: bool = True
    args: Any = None
    """The parsed command line (for an experiment's own flags)."""
    settings: LearnConfig = field(default_factory=LearnConfig)
    """The settings file's library, planner, curriculum, qlearn and world sections (or the
    defaults): every learning run of the command starts from them."""
    settings_file: str | None = None
    t0: float = field(default_factory=time.monotonic)

    @property
    def world(self) -> str:
        return self.params["world"]

    @property
    def moves(self) -> int:
        return int(self.params["moves"])

    @property
    def deadline(self) -> float:
        return self.t0 + 60.0 * self.minutes

    def stop_at(self, share: float, reserve: float = 20.0) -> Callable[[], bool]:
        """A stop test for the next run: it may use ``share`` of the time left (less a reserve)."""
        end = time.monotonic() + max(share * (self.deadline - time.monotonic() - reserve), 1.0)
        return lambda: time.monotonic() >= end

    def learn_config(self, **overrides) -> LearnConfig:
        """A copy of the settings with ``overrides`` (LearnConfig fields) on top; the
        ``[world]`` section (the arm World's) applies to the arm world only."""
        cfg = dataclasses.replace(copy.deepcopy(self.settings), **overrides)
        if "world_config" not in overrides and cfg.world != "arm":
            cfg.world_config = {}
        return cfg

    def log(self, msg: str) -> None:
        if not self.quiet:
            print(f"[{self.name} {time.monotonic() - self.t0:7.0f}s] {msg}", file=sys.stderr, flush=True)

    def printer(self) -> ProgressPrinter:
        return ProgressPrinter(stream=sys.stderr, interval=60.0, quiet=self.quiet)


def train(ctx: Context, learner: str = "slearn", label: str | None = None, moves: int | None = None,
          planner: dict[str, Any] | None = None, share: float = 1.0, seed: int | None = None,
          world: str | None = None, world_config: dict[str, Any] | None = None) -> tuple[SerialRunner, dict[str, Any]]:
    """A seeded learning run from scratch (empty library / table), its metrics in ``out/label``.

    It starts from the command's settings; ``planner`` holds PlannerConfig fields and
    ``world_config`` the arm World's that this run sets on top of them (a variant). The
    runner is returned open (its World, learner and library can go on); close it after.
    """
    budget = ctx.moves if moves is None else int(moves)
    cfg = ctx.learn_config(world=world or ctx.world, learner=learner, moves=budget,
                           seed=ctx.seed if seed is None else seed, log_every=max(100, budget // 500))
    cfg.planner = with_fields(cfg.planner, planner)
    if world_config:
        cfg.world_config = {**cfg.world_config, **world_config}
    label = label or learner
    runner = make_runner(cfg, ctx.out / label, ctx.printer())
    ctx.log(f"{label}: {learner} on {cfg.world}, {budget:,} moves, seed {cfg.seed}")
    summary = runner.run(stop=ctx.stop_at(share))
    summary["stopped_early"] = summary["moves"] < budget
    summary["budget"] = budget
    ctx.log(f"{label}: p {summary['p']:.2f} (max {summary['max_p']:.2f}) after {summary['moves']:,} moves, "
            f"{summary['seconds']:.0f} s")
    return runner, summary


def pick_learners(text: str | None, known: tuple[str, ...], default: tuple[str, ...]) -> tuple[list[str], dict[str, str]]:
    """The learners of a comparison: ``text`` (comma separated, from ``--learners``) or
    ``default``, less Stable-Baselines3's when the extra is not installed; and those skipped,
    with why."""
    names = [x.strip() for x in text.split(",") if x.strip()] if text else list(default)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"unknown learners {', '.join(unknown)}; known: {', '.join(known)}")
    skipped = {} if sb3_available() else {n: EXTRA_HINT for n in names if n in SB3_LEARNERS}
    return [n for n in names if n not in skipped], skipped


def train_shares(n: int, share: float = 0.8) -> list[float]:
    """Time caps of ``n`` training runs made one after the other, as shares of the time left
    when each starts: each may take ``share / n`` of the command's time, and what one leaves
    goes to the next; the rest of the time is for what follows the training (the phases)."""
    return [share / (n - k * share) for k in range(n)]


def with_fields(config, fields: dict[str, Any] | None):
    """A copy of a config dataclass with ``fields`` set (the same object when there are none)."""
    return dataclasses.replace(config, **fields) if fields else config


def run_result(runner: SerialRunner, summary: dict[str, Any]) -> dict[str, Any]:
    """The figures of one learning run that go into a result: milestones, final p, curve."""
    rows = runner.metrics.rows
    out = {k: summary[k] for k in ("learner", "world", "seed", "moves", "seconds", "moves_per_s", "p", "max_p",
                                   "success_rate", "episodes", "successes", "budget", "stopped_early")}
    out["first_reach"] = {str(m): summary["first_reach"].get(str(m)) for m in MARKS}
    out["library"] = summary.get("library_stats")
    out["by_start_fraction"] = summary.get("by_start_fraction")
    if "grasps" in summary:
        out["grasps"] = summary["grasps"]
    if "explored" in summary:  # the Planner's: plans taken from the library, random commands
        out["planner"] = {k: summary[k] for k in ("plans_found", "explored", "off_track", "guessed") if k in summary}
    if "qtable" in rows[-1]:
        out["qtable"] = rows[-1]["qtable"]
    out["curve"] = curve(rows)
    return out


def curve(rows: list[dict], keys=("moves", "seconds", "p", "success_rate"), points: int = 400) -> dict[str, list]:
    """Metric rows as columns, thinned to about ``points`` rows (the last row always kept)."""
    step = max(1, len(rows) // points)
    picked = rows[::step] + ([rows[-1]] if (len(rows) - 1) % step else [])
    return {k: [round(float(r[k]), 4) for r in picked if k in r] for k in keys}


def median_curve(curves: list[tuple[list, list]], points: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """The median over several runs of p against moves (``curves``: each run's moves and p), at
    ``points`` common move points up to the shortest run's end, each run's p interpolated
    between its rows: the thick line beside the seeds' thin ones."""
    grid = np.linspace(0, min(xs[-1] for xs, _ in curves), points)
    return grid, np.median([np.interp(grid, xs, ys) for xs, ys in curves], axis=0)


def first_reach(rows: list[dict], marks=MARKS, x: str = "moves") -> dict[str, Any]:
    """For each mark, ``x`` at the first row whose p reaches it (None if none does)."""
    out = {}
    for m in marks:
        hit = next((r for r in rows if r["p"] >= m), None)
        out[str(m)] = None if hit is None else hit[x]
    return out


def commit() -> str | None:
    """The commit of the code that runs (None outside a git checkout)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).resolve().parent).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def json_default(o):
    """JSON for the numpy scalars and arrays and the paths that results hold."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o))


# -- trained learners: copies, and phases at a fixed progress ---------------------------------

def held(runner: SerialRunner, p: float) -> Curriculum:
    """The runner's curriculum rule held at progress ``p`` (Eq. 2 with alpha = 0)."""
    cc = runner.cfg.curriculum
    return Curriculum(CurriculumConfig(alpha=0.0, n_t=cc.n_t, window=cc.window, p_start=p))


def clone_learner(runner: SerialRunner, seed: int, planner: dict[str, Any] | None = None):
    """A fresh learner with the trained one's knowledge (library copy, Q-table copy, or the
    SB3 model's weights), optionally with some PlannerConfig fields changed (S-Learning)."""
    cfg = dataclasses.replace(runner.cfg, planner=with_fields(runner.cfg.planner, planner))
    if cfg.learner == "slearn":
        lib = runner.library
        library = SequenceLibrary.from_snapshot(lib.snapshot(), lib.n_channels, lib.config)
        return make_learner("slearn", runner.world, runner.agent, library, cfg, seed=seed)
    if isinstance(runner.learner, Sb3Learner):
        return runner.learner.clone(CurriculumEnv(runner.world, runner.agent, held(runner, runner.curriculum.p)), seed)
    learner = make_learner(cfg.learner, runner.world, runner.agent, None, cfg, seed=seed)
    if hasattr(runner.learner, "q"):
        learner.q = copy.deepcopy(runner.learner.q)
    return learner


def phase(runner: SerialRunner, learner, moves: int, p: float, until_threshold: bool = False,
          stop: Callable[[], bool] | None = None, first: int | None = None) -> dict[str, Any]:
    """Run ``learner`` on the runner's World at fixed progress ``p`` for ``moves`` moves.

    The learner keeps learning (an S-Learning library ingests every episode, Q-learning
    updates every move, an SB3 model learns in SB3's own loop on the World wrapped in Eq. 2
    held at ``p``, rewarded by the runner's Agent goals). A phase ends at the end of a task.
    Returns the successes, success rate, the move of the first success and the move at
    which the threshold of Eq. 2 (n_t successes in the last ``window`` moves) was first met
    (``threshold_at``); with ``until_threshold`` the phase ends there. With ``first`` it
    also counts the successes of the first ``first`` moves (``early_rate``), and runs at
    least that many moves even when the threshold comes sooner, so that the rate is
    always over ``first`` moves (or all of ``moves``, if fewer).
    """
    n_t = runner.cfg.curriculum.n_t
    cur = held(runner, p)
    tally = {"moves": 0, "successes": 0, "first_success": None, "threshold_at": None, "early": 0}

    def on_move(reached: bool) -> None:
        tally["moves"] += 1
        if reached:
            tally["successes"] += 1
            tally["early"] += first is not None and tally["moves"] <= first
            if tally["first_success"] is None:
                tally["first_success"] = tally["moves"]
        if tally["threshold_at"] is None and cur.n_s >= n_t:
            tally["threshold_at"] = tally["moves"]

    def more() -> bool:  # asked before every task
        if tally["moves"] >= moves or (stop is not None and stop()):
            return False
        return not (until_threshold and tally["threshold_at"] is not None and tally["moves"] >= (first or 0))

    if isinstance(learner, Sb3Learner):
        if more():
            learner.learn_phase(CurriculumEnv(runner.world, runner.agent, cur), on_move, more, moves)
    else:
        library = getattr(learner, "library", None)
        control = Control(learner, cur)
        while more():
            episode = run_episode(runner.world, control, on_move).episode
            if episode is not None and library is not None:
                library.ingest(episode)
    tally["success_rate"] = tally["successes"] / max(tally["moves"], 1)
    early = tally.pop("early")
    if first is not None:
        tally["early_rate"] = early / max(min(first, tally["moves"]), 1)
    tally["p"] = p
    return tally


def eval_progress(*summaries: dict[str, Any], cap: float | None = None) -> float:
    """A progress both learners have trained at: the lower of their final p (floored at 0)."""
    p = max(0.0, min(float(s["p"]) for s in summaries))
    return round(min(p, cap) if cap is not None else p, 2)


# -- plots ----------------------------------------------------------------------------------

def plot_panels(path: Path, panels: list[dict], title: str = "") -> Path:
    """Several small plots side by side in one PNG.

    A panel is ``{"title", "xlabel", "ylabel", "lines": {label: (xs, ys)}}`` or, for grouped
    bars, ``{"title", "ylabel", "groups": [names], "bars": {label: [value per group]}}``;
    optional ``"ylim"``, ``"logy"``, ``"logx"`` (base 2), ``"plain_x"`` (x ticks as numbers, not
    as 100k), ``"marker"`` (of every line), ``"colors"``
    (one per bar series), ``"hlines": {label: y}``, ``"vlines": {label: x}`` and
    ``"styles": {line label: matplotlib keyword arguments}``.
    A bar whose value is None is marked "none".
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 3.8), dpi=90, squeeze=False)
    for ax, panel in zip(axes[0], panels):
        if "bars" in panel:
            groups, bars = panel["groups"], panel["bars"]
            width = 0.8 / max(len(bars), 1)
            colors = panel.get("colors") or [None] * len(bars)
            for k, ((label, values), color) in enumerate(zip(bars.items(), colors)):
                xs = np.arange(len(groups)) + (k - (len(bars) - 1) / 2) * width
                vals = [np.nan if v is None else v for v in values]
                ax.bar(xs, vals, width, label=label, color=color)
                for x, v in zip(xs, values):
                    if v is None:  # no value (an event that did not happen): say so on the axis
                        ax.text(x, 0, "none", ha="center", va="bottom", fontsize=6, rotation=90)
            ax.set_xticks(np.arange(len(groups)), groups, rotation=15, fontsize=8)
        styles = panel.get("styles", {})
        for label, (xs, ys) in panel.get("lines", {}).items():
            ax.plot(xs, ys, label=label, **{"lw": 1.3, "marker": panel.get("marker"), **styles.get(label, {})})
        for label, y in panel.get("hlines", {}).items():
            ax.axhline(y, ls="--", lw=0.9, color="grey")
            ax.text(ax.get_xlim()[0], y, f" {label}", va="bottom", fontsize=7, color="grey")
        for label, x in panel.get("vlines", {}).items():
            ax.axvline(x, ls="--", lw=0.9, color="grey", label=label)
        if "lines" in panel and not panel.get("plain_x"):  # moves run to 10^5 and more: 100k, not 100000 run together
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        if panel.get("logy"):
            ax.set_yscale("log")
        if panel.get("logx"):
            ax.set_xscale("log", base=2)
        if "ylim" in panel:
            ax.set_ylim(*panel["ylim"])
        ax.set_title(panel.get("title", ""), fontsize=9)
        ax.set_xlabel(panel.get("xlabel", ""))
        ax.set_ylabel(panel.get("ylabel", ""))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def per_variant(runs: dict[str, dict], **fields: str) -> dict[str, dict]:
    """``{name: {variant: run[field]}}`` for each ``name=field``: a comparison's summary."""
    return {name: {k: r[field] for k, r in runs.items()} for name, field in fields.items()}


def compare(ctx: Context, variants: dict[str, dict], plot: str, title: str) -> dict[str, Any]:
    """Learning runs from scratch, one per variant (``{label: train keyword arguments, plus
    "name" for the plot}``), same seed and budget, time shared equally; their results and one
    progress plot of all of them."""
    from slearn.shared.metrics import plot_progress

    runs, rows = {}, {}
    for k, (label, kw) in enumerate(variants.items()):
        kw = dict(kw)
        name = kw.pop("name", label)
        runner, summary = train(ctx, label=label, share=1.0 / (len(variants) - k), **kw)
        try:
            runs[label] = run_result(runner, summary)
            rows[name] = runner.metrics.rows
        finally:
            runner.close()
    plot_progress(rows, ctx.out / plot, title=title)
    return runs
