"""The outside baselines: Stable-Baselines3's PPO and A2C on the same World and Eq. 2.

The paper sets S-Learning beside reinforcement learners (section I.A); these are the ones
users of the field run, not written again: ``slearn learn --learner ppo|a2c``. They need the
optional extra (``pip install -e '.[baselines]'``: Stable-Baselines3 on PyTorch, CPU).

Same as every learner here: the World (seeded with the run's seed), the Agent's goals
(reward 1 when reached, else 0; the task ends there), Eq. 2 applied after every move from
the learner's own successes (:class:`~slearn.shared.curriculum_env.CurriculumEnv`), the
learner seeded with seed + 1, the move budget (training stops at exactly that many moves),
``metrics.jsonl`` rows and Fig. 4 (the metrics are written from an SB3 callback).
Hyperparameters are SB3's defaults with ``MlpPolicy``, untuned; torch runs one thread, as
the serial runner runs one core.

In the experiments that measure trained learners on a new goal or under a fault, a copy of a
trained model (:meth:`Sb3Learner.clone`: saved to memory and loaded on the new env) goes on
learning there with SB3's own loop (:meth:`Sb3Learner.learn_phase`), as the S-Learning
library goes on ingesting and Q-learning goes on updating. PPO updates once per rollout of
``n_steps`` (2,048) moves and A2C every 5 moves: a PPO phase shorter than a rollout only acts.
"""

from __future__ import annotations

import io
import time
from typing import Any, Callable

import numpy as np

from slearn.services.runner_serial import SB3_LEARNERS, SerialRunner
from slearn.shared.agent import Agent
from slearn.shared.curriculum_env import CurriculumEnv

EXTRA_HINT = "Stable-Baselines3 is not installed: pip install -e '.[baselines]'"


def available() -> bool:
    """Whether the extra is installed."""
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def _algo(kind: str):
    import stable_baselines3

    return {"ppo": stable_baselines3.PPO, "a2c": stable_baselines3.A2C}[kind]


class Sb3Learner:
    """A PPO or A2C model behind the learner interface (acting only: it learns in SB3's
    ``learn``, during training and in :meth:`learn_phase`). The peers of section I.A."""

    def __init__(self, kind: str, world, agent: Agent, seed: int | None = None):
        if kind not in SB3_LEARNERS:
            raise ValueError(f"unknown SB3 learner {kind!r}; known: {SB3_LEARNERS}")
        if not available():
            raise RuntimeError(EXTRA_HINT)
        self.name = kind
        self.world, self.agent, self.seed = world, agent, seed
        self.model = None
        self._state = None

    def build(self, env) -> None:
        import torch

        torch.set_num_threads(1)
        self.model = _algo(self.name)("MlpPolicy", env, seed=self.seed, device="cpu", verbose=0)

    def clone(self, env, seed: int) -> "Sb3Learner":
        """A copy with this model's trained weights and optimiser state, on ``env``, seeded with
        ``seed``: every copy starts from the same training, and none changes this one."""
        buf = io.BytesIO()
        self.model.save(buf)
        buf.seek(0)
        twin = Sb3Learner(self.name, self.world, self.agent, seed=seed)
        twin.model = _algo(self.name).load(buf, env=env, device="cpu")
        twin.model.set_random_seed(seed)
        return twin

    def learn_phase(self, env, on_move: Callable[[bool], None], more: Callable[[], bool], moves: int) -> None:
        """Go on learning on ``env`` with SB3's own loop, from a fresh task.

        ``on_move`` hears after every move whether it reached the goals; at the end of every
        task ``more`` says whether to start another (at most about ``moves`` in all).
        """
        self.model.set_env(env)  # and a reset: the phase starts with a task of its own
        # The callback ends the phase at the end of a task; SB3's budget only has to outlast
        # the last task, which may start at move ``moves - 1``.
        slack = int(getattr(env, "max_moves", 0) or 0) or moves
        self.model.learn(total_timesteps=moves + slack, callback=_phase_callback(on_move, more),
                         reset_num_timesteps=False)

    def begin_episode(self, state: np.ndarray, progress: float = 0.0) -> None:
        self._state = state

    def act(self, state: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(self.world.layout.to_dense(state), deterministic=False)
        return np.asarray(action, dtype=np.int64).reshape(self.world.n_actuators)

    def observe(self, next_state: np.ndarray) -> bool:
        self._state = next_state
        return self.agent.reached(next_state)

    def end_episode(self):
        return None

    def nbytes(self) -> int:
        """Bytes the model learns with: the policy's parameters, the optimiser's state (Adam's
        two moments for PPO, RMSprop's one for A2C) and the rollout buffer's arrays."""
        import torch

        tensors = list(self.model.policy.parameters())
        for state in self.model.policy.optimizer.state.values():
            tensors += [v for v in state.values() if isinstance(v, torch.Tensor)]
        arrays = [v for v in vars(self.model.rollout_buffer).values() if isinstance(v, np.ndarray)]
        return sum(t.numel() * t.element_size() for t in tensors) + sum(a.nbytes for a in arrays)


def _callback(runner: "Sb3Runner", budget: int, stop: Callable[[], bool] | None):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        """Counts moves and tasks, logs a metrics row every ``log_every`` moves, ends the budget."""

        def __init__(self):
            super().__init__()
            self.next_log = runner.cfg.log_every

        def _on_step(self) -> bool:
            runner.mark_progress()
            if runner.moves >= self.next_log:
                self.next_log += runner.cfg.log_every
                runner.printer(runner.record())
            return runner.moves < budget and not (stop and stop())

    return Progress()


def _phase_callback(on_move: Callable[[bool], None], more: Callable[[], bool]):
    from stable_baselines3.common.callbacks import BaseCallback

    class Phase(BaseCallback):
        """Tells every move's outcome; at the end of a task, goes on only while ``more()``."""

        def _on_step(self) -> bool:
            on_move(bool(self.locals["infos"][0]["reached"]))
            return not self.locals["dones"][0] or more()

    return Phase()


class Sb3Runner(SerialRunner):
    """The serial runner for an SB3 learner: SB3's own loop, on the World wrapped in Eq. 2."""

    def __init__(self, cfg, out=None, printer=None):
        super().__init__(cfg, out, printer)
        self.env = CurriculumEnv(self.world, self.agent, self.curriculum)
        self.learner.build(self.env)

    def run(self, moves: int | None = None, stop: Callable[[], bool] | None = None) -> dict[str, Any]:
        budget = self.cfg.moves if moves is None else moves
        self.started = time.perf_counter()
        self.record()
        if budget > self.moves:
            self.learner.model.learn(total_timesteps=budget - self.moves, callback=_callback(self, budget, stop),
                                     reset_num_timesteps=False)
        final = self.record()
        self.printer(final, force=True)
        return self.summary(final)

    # SB3 runs its own loop on the wrapped World, so the figures are the wrapper's.
    @property
    def moves(self) -> int:
        return self.env.moves

    @property
    def episodes(self) -> int:
        return self.env.episodes

    @property
    def successes(self) -> int:
        return self.env.successes

    @property
    def outcomes(self) -> list[tuple[int, bool]]:
        return self.env.outcomes
