"""The simulated world as a Gymnasium environment: the agent laughs (or not) every 25 ms.

One person of a simulated dialog is controlled by the agent's actions (``1`` = laughing during this
step), the other is the user. The observation is the state (209 numbers with the default
``FeatureConfig``; ``features=`` gives another) that the toolkit's streaming extractor computes from
the user's microphone (their voice and a little of the agent's, :mod:`backchannel.sim._microphone`); the
reward is the pace of the connection events that the reward counts (by default the user's and the
mutual ones; ``RewardConfig``). The future-aligned pace of docs/design.md needs
15 s of the future, which an online environment does not have, so the environment pays the
*past*-aligned pace (events in the last 15 s / 15 s) and reports every step's events in
``info["ce"]``; the ground-truth values (``branch_value``, ``deployed_value``) use the future
alignment, as the dataset does.

Episodes are whole dialogs (``minutes``); their end is a truncation, never a termination. The first
observation comes after 1 s of history (the agent silent until then).

In the world of several kinds (``SimConfig(kinds=...)``) the action space is ``Discrete(K + 1)``: 0 is
none and k is ``config.kinds[k - 1]`` (the codes of :class:`backchannel.actions.ActionsConfig` with
``actions = config.kinds``), and ``info`` also names the kind the agent performs and the user's opening
(``"doing"``, ``"opening"``: a kind's name or ``"none"``; an array of them, one per dialog, from the vector
environment).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from backchannel.config import FeatureConfig
from backchannel.sim._config import SimConfig
from backchannel.sim._microphone import UserMicrophone, check_ears
from backchannel.sim._people import session_persons
from backchannel.sim._world import WORLD_CODE, StepOut, World

__all__ = ["ENV_ID", "BackchannelEnv", "BackchannelVectorEnv", "register_envs"]

ENV_ID = "backchannel/LaughSim-v0"
_BOUND = float(np.finfo(np.float32).max)  # states are unbounded in principle; finite for the checker
_KIND_NAMES = np.array(["none", *WORLD_CODE], dtype=object)  # a WORLD_CODE (1, 2, ... in order) -> its kind


def register_envs() -> None:
    """Register the environment with Gymnasium (also run by Gymnasium's plugin entry point)."""
    if ENV_ID not in gym.registry:
        gym.register(
            id=ENV_ID,
            entry_point="backchannel.sim._env:BackchannelEnv",
            vector_entry_point="backchannel.sim._env:BackchannelVectorEnv",
            disable_env_checker=False,
        )


class _Dialogs:
    """N simulated dialogs with their audio and the user microphones' streaming features (one row each)."""

    def __init__(self, config: SimConfig, n: int, seeds: list[int], features: FeatureConfig | None = None) -> None:
        self.c = config
        self.n = n
        persons = [session_persons(config, s, s % config.sessions) for s in seeds]
        controlled = np.zeros((n, 2), bool)
        controlled[:, 1] = True
        self.world = World(config, persons, [np.random.SeedSequence([s, 2]) for s in seeds], controlled=controlled)
        render_seeds = np.stack([np.random.SeedSequence([s, 3]).generate_state(2, np.uint64) for s in seeds])
        self.microphone = UserMicrophone.fresh(config, persons, render_seeds, 0, features)  # person 0 is the user
        self.window = config.steps(config.reward_window_s)
        self.ce_history = np.zeros((n, self.window), np.int64)
        self.steps = 0
        self.world_codes = np.array([0, *(WORLD_CODE[k] for k in config.kinds)], np.int64)  # env code -> world

    def advance(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, StepOut]:
        out = self.world.step(self.world_codes[np.asarray(actions, np.int64)] if self.c.multi else actions)
        obs, have = self.microphone.hear(out)  # zeros where a microphone has less than 1 s yet
        self.ce_history = np.roll(self.ce_history, -1, axis=1)
        from backchannel.sim._truth import reward_of, user_events

        self.ce_history[:, -1] = user_events(out, 0, reward_of(self.c, None))
        self.steps += 1
        return obs, have, out

    def pace(self) -> np.ndarray:
        return np.asarray(self.ce_history.sum(axis=1) / self.c.reward_window_s, dtype=np.float64)

    def warm_up(self) -> np.ndarray:
        """Run the agent silent until the first state exists; return it."""
        while True:
            obs, have, _ = self.advance(np.zeros(self.n, np.int64))
            if have.all():
                return obs


class BackchannelEnv(gym.Env[np.ndarray, np.int64]):
    """One simulated dialog; see the module docstring. ``gymnasium.make("backchannel/LaughSim-v0")``."""

    metadata = {"render_modes": []}

    def __init__(
        self, config: SimConfig | None = None, *, minutes: float | None = None, features: FeatureConfig | None = None
    ) -> None:
        base = config or SimConfig()
        self.config = base if minutes is None else dataclasses.replace(base, minutes=minutes)
        self.features = features or FeatureConfig()
        """how the user's microphone becomes the observation (the policy's dataset's ``[features]``)"""
        check_ears(self.config, self.features)
        self.observation_space = spaces.Box(-_BOUND, _BOUND, shape=(self.features.n_state_features,), dtype=np.float32)
        self.action_space = spaces.Discrete(len(self.config.kinds) + 1)
        self._dialogs: _Dialogs | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        dialog_seed = int(self.np_random.integers(2**31))
        self._dialogs = _Dialogs(self.config, 1, [dialog_seed], self.features)
        obs = self._dialogs.warm_up()[0]
        return obs, {"dialog_seed": dialog_seed, "step": self._dialogs.steps}

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._dialogs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        obs, _, out = self._dialogs.advance(np.array([int(action)]))
        truncated = self._dialogs.steps >= self.config.n_steps
        info: dict[str, Any] = {
            "ce": int(out.ce[0]),
            "engagement": float(out.engagement[0, 0]),
            "opportunity": bool(out.opportunity[0, 0]),
            "step": self._dialogs.steps,
        }
        if out.doing is not None and out.opening is not None:
            info["doing"] = str(_KIND_NAMES[out.doing[0, 1]])
            info["opening"] = str(_KIND_NAMES[out.opening[0, 0]])
        return obs[0], float(self._dialogs.pace()[0]), False, truncated, info


class BackchannelVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` simulated dialogs in one vectorised world (one dynamics step for all, one render).

    All dialogs have the same length, so all truncate together and are reset together on the next
    step (Gymnasium's next-step autoreset).
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int,
        config: SimConfig | None = None,
        *,
        minutes: float | None = None,
        features: FeatureConfig | None = None,
    ) -> None:
        base = config or SimConfig()
        self.config = base if minutes is None else dataclasses.replace(base, minutes=minutes)
        self.features = features or FeatureConfig()
        check_ears(self.config, self.features)
        self.num_envs = num_envs
        self.single_observation_space = spaces.Box(
            -_BOUND, _BOUND, shape=(self.features.n_state_features,), dtype=np.float32
        )
        self.single_action_space = spaces.Discrete(len(self.config.kinds) + 1)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._dialogs: _Dialogs | None = None
        self._needs_reset = False
        self._rng = np.random.default_rng()

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self._rng = np.random.default_rng(seed if isinstance(seed, int) else seed[0])
        seeds = [int(s) for s in self._rng.integers(2**31, size=self.num_envs)]
        self._dialogs = _Dialogs(self.config, self.num_envs, seeds, self.features)
        self._needs_reset = False
        return self._dialogs.warm_up(), {"dialog_seed": np.array(seeds)}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._dialogs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if self._needs_reset:
            obs, first = self.reset()
            zeros = np.zeros(self.num_envs)
            return obs, zeros, np.zeros(self.num_envs, bool), np.zeros(self.num_envs, bool), first
        obs, _, out = self._dialogs.advance(np.asarray(actions, np.int64))
        truncated = np.full(self.num_envs, self._dialogs.steps >= self.config.n_steps)
        self._needs_reset = bool(truncated.all())
        info: dict[str, Any] = {
            "ce": out.ce.copy(),
            "engagement": out.engagement[:, 0].copy(),
            "opportunity": out.opportunity[:, 0].copy(),
        }
        if out.doing is not None and out.opening is not None:
            info["doing"] = _KIND_NAMES[out.doing[:, 1]]
            info["opening"] = _KIND_NAMES[out.opening[:, 0]]
        return obs, self._dialogs.pace(), np.zeros(self.num_envs, bool), truncated, info
