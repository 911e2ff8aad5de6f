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
"""

from __future__ import annotations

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


class Sb3Learner:
    """A PPO or A2C model behind the learner interface (acting only: it learns in ``learn``)."""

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
        import stable_baselines3
        import torch

        torch.set_num_threads(1)
        algo = {"ppo": stable_baselines3.PPO, "a2c": stable_baselines3.A2C}[self.name]
        self.model = algo("MlpPolicy", env, seed=self.seed, device="cpu", verbose=0)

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
