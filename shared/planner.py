"""The Planner of BECCA (section II.A.2) running S-Learning's control (section II.B).

At each move the Planner either follows the plan in execution or, when it has none, asks
the library for one (matching the most recent state against the stored sequences); when
nothing matches it explores with a random command. A plan carries an expectation: the goal
comes within ``plan.expected`` moves. When the goal comes in time the plan succeeded; when
the plan's commands run out without it, it failed. Either way the outcome goes into the
:class:`Episode` the Planner hands over at the end of the task, for the Engine to reinforce,
weaken and append (section II.B).

``rematch=True`` is the alternative the experiments compare against: re-match against the
newest state at every move and switch to a better plan when one appears (a dropped plan gets
no outcome). The Planner reads a library but never writes it: in one process it reads the
Engine's library itself, over Zenoh a replica that the Engine keeps current.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slearn.shared.agent import Agent
from slearn.shared.chaining import ChainedPlan, chain_plan
from slearn.shared.episode import Episode, PlanOutcome
from slearn.shared.exploration import random_command
from slearn.shared.library import SequenceLibrary
from slearn.shared.plans import SELECT_RULES, GoalView, GuessedPlan, Plan, guess_plan, select_plan_fast


CHAIN_OUTCOMES = ("entry", "none")


@dataclass
class PlannerConfig:
    """How the Planner chooses and follows plans."""

    select: str = "nearest"
    """Plan selection: "nearest" (the default since 2026-12-24: the candidate differing from
    the current state in the fewest channels first, then fewest moves, then weight; unlike
    Eq. 1 it counts the channels on in either state alone), "length" (fewest moves to the
    goal, then weight), "weight" (weight first) or "similarity" (the candidate most like the
    current state by Eq. 1 first, then fewest moves). "nearest" and "similarity" are the
    exhaustive selection, which lists every match: slower on a large library than the walk
    that finds "length" and "weight" (docs/deploy.md)."""
    rematch: bool = False
    """Re-match at every move; False executes each plan to its end, as the paper does."""
    history: int = 1
    """How many most recent states a candidate must match (1: the newest only)."""
    explore_epsilon: float = 0.0
    """Chance of a random command even when a plan is in execution."""
    careless: float = 0.02
    """"Carelessness" (section II.C): the chance that two subsequent commands of a plan are
    executed as one (the World's ``combine``), which drives sequences toward their optimal
    length: a shorter trail that still reaches the goal is new, so it is stored and preferred."""
    avoid_predicted_failures: bool = True
    """When every plan that matches is one a stored failure record predicts to fail from
    here, explore (a random command) instead of replaying it (false: replay it). The paper
    stores failures "allowing future prediction of the same failure" but does not say what
    a prediction changes; with 21-channel joint bands exploring ends the early plateau on
    every seed measured (docs/results.md, section 1e)."""
    avoid_chance: float = 1.0
    """With ``avoid_predicted_failures``: the chance that a predicted failure is avoided
    (explored instead); otherwise it is replayed. 1.0 always avoids, 0.0 is the same as
    ``avoid_predicted_failures = false``; in between, each move that finds only predicted
    failures draws which (docs/results.md, section 1e)."""
    avoid_within: int = 0
    """With ``avoid_predicted_failures``: avoid only a predicted failure that has at most this
    many moves to the goal (near it, where a random command often grasps), and replay a
    longer one; 0 avoids any."""
    avoid_first: int = 0
    """With ``avoid_predicted_failures``: avoid only in the first this many moves of a task
    (from its start, where replaying takes the arm off every stored trail), and replay later
    on; 0 avoids at any move."""
    explore_moving: float = 1.0
    """When exploring: the chance that the random command moves each actuator (1.0: every
    actuator gets a uniformly random magnitude, zero included; below 1, the others hold;
    ``shared/exploration.py``)."""
    daisy_chain: bool = False
    """When no single sequence leads from the current state to the goals, chain several
    through matching stored states (section II.B's daisy-chaining; ``shared/chaining.py``)."""
    chain_chance: float = 1.0
    """With ``daisy_chain``: the chance that a move with no single plan searches for a chain;
    otherwise it explores, as without chaining (1.0: every such move searches). Chains took
    the place of the random commands that end the early plateau (docs/results.md, section 6)."""
    chain_outcome: str = "entry"
    """With ``daisy_chain``: what a chained plan's outcome does to the library. "entry": it
    reinforces or weakens the sequence the chain entered through, as a plain plan's does (a
    failure also appends the moves the chain made along that sequence, up to its first jump,
    as that sequence's failure record: the later moves followed other sequences); "none": no
    outcome, since a chain is made of several sequences and its failure does not say whose it
    was (a chain that reaches the goal still leaves its trail as a new sequence); on five seeds
    it learns less than "entry" (docs/results.md, section 6)."""
    guess: bool = True
    """When a task's first state matches no stored state at all, replay the plan of the
    nearest stored state instead of a random command (``plans.guess_plan``: the fewest
    channels differing, among the success sequences' states with a goal ahead). Beyond the
    paper, whose robot "made random movements until it got sufficiently close to a familiar
    position": far along the start path random commands practically never get there
    (docs/results.md, section 1e, "Why far starts fail"). A guessed plan matched nothing, so
    it predicts nothing: it gets no outcome, and a guess that reaches the goal leaves its
    trail as a new sequence. On by default since 2026-12-24; it scans every stored state
    (about 7 ms at 100,000), at most once a task."""
    drop_off_track: bool = False
    """While a plan executes, compare each state it leads to with the state its sequence
    stored at that step (Eq. 1 at the library's threshold); when they no longer match, the
    plan has failed there: its outcome is recorded at that move and the next move matches
    the library again, instead of replaying the rest of a trail the World has left. (The
    paper replays a matched sequence to its end and says nothing of checking it on the way;
    on five seeds the check learns less: docs/results.md, section 1e.)"""

    def __post_init__(self):
        if self.select not in SELECT_RULES:
            raise ValueError(f"select must be one of {SELECT_RULES}")
        if self.history < 1:
            raise ValueError("history must be at least 1")
        if self.avoid_within < 0 or self.avoid_first < 0:
            raise ValueError("avoid_within and avoid_first must be at least 0")
        if not 0.0 <= self.avoid_chance <= 1.0:
            raise ValueError("avoid_chance must be in [0, 1]")
        if not 0.0 <= self.chain_chance <= 1.0:
            raise ValueError("chain_chance must be in [0, 1]")
        if self.chain_outcome not in CHAIN_OUTCOMES:
            raise ValueError(f"chain_outcome must be one of {CHAIN_OUTCOMES}")
        if not 0.0 < self.explore_moving <= 1.0:
            raise ValueError("explore_moving must be in (0, 1]")


class Planner:
    """S-Learning control for one World: plans from the library, else exploration."""

    name = "slearn"

    def __init__(
        self,
        library: SequenceLibrary,
        agent: Agent,
        n_actuators: int,
        n_magnitudes: int,
        config: PlannerConfig | None = None,
        seed: int | None = None,
        worker: str = "",
        combine=None,
    ):
        self.library = library
        self.agent = agent
        self.n_actuators = n_actuators
        self.n_magnitudes = n_magnitudes
        self.config = config or PlannerConfig()
        self.rng = np.random.default_rng(seed)
        self.worker = worker
        self.combine = combine
        self.careless_moves = 0
        self.view = GoalView(library, agent.goals)
        self.plans_found = 0
        self.explored = 0
        self.off_track = 0
        """Plans dropped because the World left their trail (``drop_off_track``)."""
        self.guessed = 0
        """Plans guessed from the nearest stored state (``guess``); also in ``plans_found``."""
        self._reset_episode([])

    def _reset_episode(self, states) -> None:
        self.states: list[np.ndarray] = states
        self.commands: list[np.ndarray] = []
        self.outcomes: list[PlanOutcome] = []
        self.plan: Plan | None = None
        self.plan_start = 0
        self.plan_step = 0
        self.plan_entry_end: int | None = None
        """For a chained plan: the move index after its last move along the sequence it
        entered through (set once that segment is done)."""
        self.progress = 0.0

    # -- the episode --------------------------------------------------------------------

    def begin_episode(self, state: np.ndarray, progress: float = 0.0) -> None:
        self._reset_episode([state])
        self.progress = progress
        self.view.set_goals(self.agent.goals)

    def random_command(self) -> np.ndarray:
        return random_command(self.rng, self.n_actuators, self.n_magnitudes, self.config.explore_moving)

    def act(self, state: np.ndarray) -> np.ndarray:
        """The command for this move."""
        cfg = self.config
        if self.plan is None or cfg.rematch:
            found = self._select()
            if found is None and cfg.daisy_chain and (cfg.chain_chance >= 1.0 or self.rng.random() < cfg.chain_chance):
                found = chain_plan(self.library, self.view, self.states[-1])
            if found is None and cfg.guess and not self.commands:
                found = guess_plan(self.library, self.view, self.states[-1])
                self.guessed += found is not None
            if found is not None and not self._continues(found):
                self.plan, self.plan_start, self.plan_step = found, len(self.commands), 0
                self.plan_entry_end = None
                self.plans_found += 1
        if self.plan is not None and not (cfg.explore_epsilon and self.rng.random() < cfg.explore_epsilon):
            cmd = self.plan.commands[self.plan_step]
            self.plan_step += 1
            if (self.combine is not None and cfg.careless and self.plan_step < self.plan.expected
                    and self.rng.random() < cfg.careless):
                cmd = self.combine(cmd, self.plan.commands[self.plan_step])
                self.plan_step += 1
                self.careless_moves += 1
            if (isinstance(self.plan, ChainedPlan) and self.plan_entry_end is None
                    and self.plan_step >= self.plan.segments[0][2]):
                self.plan_entry_end = len(self.commands) + 1
        else:
            cmd = self.random_command()
            self.explored += 1
        self.commands.append(np.asarray(cmd, dtype=np.int64))
        return self.commands[-1]

    def _select(self) -> Plan | None:
        """The library's plan for the newest state(s), None where a predicted failure is avoided."""
        cfg = self.config
        avoid = cfg.avoid_predicted_failures
        partly = avoid and (cfg.avoid_chance < 1.0 or cfg.avoid_within > 0 or cfg.avoid_first > 0)
        found = select_plan_fast(self.library, self.view, self.states[-cfg.history :], cfg.select, cfg.history,
                                 avoid_predicted=avoid and not partly)
        if (partly and found is not None and found.predicted_failure
                and (not cfg.avoid_within or found.expected <= cfg.avoid_within)
                and (not cfg.avoid_first or len(self.commands) < cfg.avoid_first)
                and (cfg.avoid_chance >= 1.0 or self.rng.random() < cfg.avoid_chance)):
            return None
        return found

    def _continues(self, found: Plan) -> bool:
        """In rematch mode: the newly found plan is just the current one, one move on."""
        p = self.plan
        return p is not None and found.seq_id == p.seq_id and found.offset == p.offset + self.plan_step

    def observe(self, next_state: np.ndarray) -> bool:
        """Record the state a move led to; return whether it reached the goals."""
        self.states.append(next_state)
        reached = self.agent.reached(next_state)
        if self.plan is not None and (reached or self.plan_step >= self.plan.expected
                                      or (self.config.drop_off_track and self._off_track(next_state))):
            self._close_plan(reached)
        return reached

    def _off_track(self, state: np.ndarray) -> bool:
        """Whether ``state`` no longer matches the one the plan's sequence stored at this step
        (a sequence the library no longer holds, and a chain of several, are followed to
        their end)."""
        seq = self.library.sequences.get(self.plan.seq_id)
        if seq is None or isinstance(self.plan, (ChainedPlan, GuessedPlan)):
            return False
        if self.library.rows_match(state, [seq.rows[self.plan.offset + self.plan_step]])[0]:
            return False
        self.off_track += 1
        return True

    def _close_plan(self, success: bool) -> None:
        p, self.plan = self.plan, None
        if isinstance(p, GuessedPlan) or (isinstance(p, ChainedPlan) and self.config.chain_outcome == "none"):
            return  # no outcome
        end = len(self.commands)
        if isinstance(p, ChainedPlan) and not success and self.plan_entry_end is not None:
            end = min(end, self.plan_entry_end)  # the failure record's moves: the entry's own
        self.outcomes.append(PlanOutcome(p.seq_id, p.offset, self.plan_start, p.expected, end, success))

    def end_episode(self) -> Episode:
        """The episode's trail and plan outcomes (a plan cut off by the reset gets none)."""
        reached = len(self.states) > 1 and self.agent.reached(self.states[-1])
        ep = Episode(
            states=self.states,
            commands=np.array(self.commands, dtype=np.int64).reshape(len(self.commands), self.n_actuators),
            goal_reached=reached,
            plans=self.outcomes,
            worker=self.worker,
            progress=self.progress,
        )
        self._reset_episode([])
        return ep
