"""Ground truth: the true value of a policy in the simulated world, with Monte Carlo intervals.

A policy (:mod:`backchannel.sim._policies`) is called once per step for a batch of rows and gives the
probabilities of its actions; the world acts on the codes drawn from them.

The value of a policy at a step is the discounted return over the next ``horizon`` steps,
``sum_k gamma^k r_{t+k}``, with ``r`` the pace of connection events in ``[t, t + 15 s)`` (truncated
at the dialog's end, as in the dataset). Two quantities:

(a) :func:`deployed_value`: the policy acts for whole dialogs; the mean over every window start.
(b) :func:`branch_value`: from start points of a recorded dialog, the recorded history up to the
    start, the policy for ``horizon`` steps, then the recorded behaviour again — exactly what
    step-wise importance sampling estimates from the recording.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from backchannel.config import FeatureConfig
from backchannel.reward import RewardConfig, counted_events
from backchannel.sim._config import SimConfig
from backchannel.sim._microphone import MicrophoneSnapshot, UserMicrophone
from backchannel.sim._policies import PolicyView, SimPolicy, as_policy, draw_actions
from backchannel.sim._world import StepOut, World

__all__ = [
    "BranchResult",
    "Estimate",
    "branch_value",
    "branch_values_many",
    "deployed_value",
    "deployed_values_many",
    "reward_of",
    "user_events",
    "window_values",
]


def reward_of(config: SimConfig, reward: RewardConfig | None) -> RewardConfig:
    """The reward config the truth counts with: the dataset's, or the default with the world's window."""
    return reward if reward is not None else RewardConfig(window_s=config.reward_window_s)


def user_events(out: StepOut, user: np.ndarray | int, reward: RewardConfig) -> np.ndarray:
    """(N,) the CEs of one step that ``reward`` counts, with ``user`` the user's person in each row."""
    users = np.broadcast_to(np.asarray(user), (out.events.shape[0],))
    ordered = np.where((users == 0)[:, None, None], out.events, out.events[:, :, ::-1])
    return counted_events(ordered, reward)


@dataclass(frozen=True)
class Estimate:
    """A Monte Carlo estimate with its 95 % confidence interval."""

    mean: float
    low: float
    high: float
    n: int
    """independent samples behind it (dialogs or rollouts)"""

    @staticmethod
    def of(samples: Sequence[float] | np.ndarray) -> Estimate:
        x = np.asarray(samples, dtype=np.float64)
        half = 1.96 * x.std(ddof=1) / math.sqrt(len(x)) if len(x) > 1 else float("inf")
        return Estimate(float(x.mean()), float(x.mean() - half), float(x.mean() + half), len(x))

    def __str__(self) -> str:
        return f"{self.mean:.3f} [{self.low:.3f}, {self.high:.3f}]"


def window_values(
    ce: np.ndarray, *, config: SimConfig, horizon: int = 200, gamma: float = 0.99, reward: RewardConfig | None = None
) -> np.ndarray:
    """Discounted returns over ``horizon`` steps from every start of one dialog's CE counts.

    ``ce`` is (n_steps,) connection events per step; the reward at t is the pace over
    ``[t, t + window)``, truncated at the end. Returns (n_steps - horizon + 1,) values.
    """
    from backchannel.reward import window_returns

    return window_returns(ce, step_s=config.step_s, config=reward_of(config, reward), horizon=horizon, gamma=gamma)


def deployed_value(
    policy: SimPolicy | None,
    *,
    config: SimConfig | None = None,
    dialogs: int = 40,
    seed: int = 0,
    horizon: int = 200,
    gamma: float = 0.99,
) -> Estimate:
    """(a) The policy laughs for person 1 over whole dialogs (person 0 is the user); ``None`` runs the
    recorded behaviour. The mean over dialogs of the mean window value, with a 95 % interval over
    dialogs (independent samples)."""
    values = deployed_values_many([policy], config=config, dialogs=dialogs, seed=seed, horizon=horizon, gamma=gamma)
    return Estimate.of(values[0])


@dataclass
class _Streams:
    """The rows of one world that rollouts run on, rollout r on row ``slot[r]``, with their observations.

    Rollouts fed the same actions from the same state are the same row of the world, its microphone and
    its observations; :meth:`split` forks a row where its rollouts' actions part. The microphone (None:
    no policy listens) hears rows ``heard`` of the world (None: all of them).
    """

    world: World
    microphone: UserMicrophone | None
    obs: np.ndarray
    """(rows, state width) what the user's microphone gave each row at the last step"""
    users: np.ndarray
    """(rows,) the user's person in each row"""
    slot: np.ndarray
    heard: np.ndarray | None = None
    hidden: StepOut | None = None

    def act(
        self, policies: Sequence[SimPolicy | None], groups: Sequence[np.ndarray], uniforms: np.ndarray | None
    ) -> np.ndarray:
        """(rollouts,) each policy's actions on its rollouts ``groups[i]``, drawn with ``uniforms`` (one per
        rollout); with None the policies only watch (recurrent memory, the gate) and the actions are 0."""
        assert self.hidden is not None
        t = self.world.t[self.slot]
        actions = np.zeros(len(self.slot), np.int64)
        for policy, g in zip(policies, groups, strict=True):
            if policy is None:
                continue
            at = self.slot[g]
            seen = self.obs[at] if policy.needs_observation else None
            view = PolicyView(seen, _rows(self.hidden, at), self.users[at], t[g])
            if uniforms is None:
                policy(view)
            else:
                actions[g] = draw_actions(policy, view, uniforms[g])
        return actions

    def advance(self, actions: np.ndarray, reward: RewardConfig, *, hear: bool) -> np.ndarray:
        """One step of the world with each rollout's action; (rollouts,) the user's events that ``reward``
        counts (0 past the dialog's end). ``hear``: the microphone hears the step."""
        t = self.world.t[self.slot]
        by_row = np.zeros(self.world.n, np.int64)
        by_row[self.slot] = actions
        self.hidden = out = self.world.step(by_row)
        if hear and self.microphone is not None:
            rows = np.arange(self.world.n) if self.heard is None else self.heard
            states, ready = self.microphone.hear(out if self.heard is None else _rows(out, rows))
            self.obs[rows[ready]] = states[ready]
        return np.where(t < self.world.c.n_steps, user_events(out, self.users, reward)[self.slot], 0)

    def split(self, by: np.ndarray) -> None:
        """Fork every row whose rollouts now differ in ``by`` (small non-negative ints per rollout)."""
        width = int(by.max()) + 1
        pairs, inverse = np.unique(self.slot * width + by, return_inverse=True)
        parent = pairs // width
        keeps = np.r_[True, parent[1:] != parent[:-1]]  # a row's first value keeps it
        if keeps.all():
            return
        forks = parent[~keeps]
        target = parent.copy()
        target[~keeps] = self.world.n + np.arange(len(forks))
        self.world.fork(forks)
        if self.microphone is not None:
            self.microphone.fork(forks)
        self.obs = np.concatenate([self.obs, self.obs[forks]])
        self.users = np.concatenate([self.users, self.users[forks]])
        if self.hidden is not None:
            self.hidden = _rows(self.hidden, np.r_[np.arange(len(self.hidden.ce)), forks])
        self.slot = target[inverse]


def _rows(out: StepOut, rows: np.ndarray) -> StepOut:
    fields = (getattr(out, f.name) for f in dataclasses.fields(StepOut))
    return StepOut(*(None if x is None else x[rows] for x in fields))  # type: ignore[arg-type]


def deployed_values_many(
    policies: Sequence[SimPolicy | object | None],
    *,
    config: SimConfig | None = None,
    dialogs: int = 40,
    seed: int = 0,
    horizon: int = 200,
    gamma: float = 0.99,
    sessions: Sequence[int] | None = None,
    agent: int | Sequence[int] = 1,
    first_dialog: int = 0,
    progress: bool = False,
    reward: RewardConfig | None = None,
    features: FeatureConfig | None = None,
) -> np.ndarray:
    """(policies, dialogs): per dialog, the mean window value of each policy deployed (see
    :func:`deployed_value`), the policies run as rows of one world. The same ``seed`` gives the same
    dialogs for every policy, so differences are paired: :meth:`Estimate.of` of the differences.

    Dialog ``i`` is between the persons of session ``sessions[i % len(sessions)]`` (by default
    ``i % config.sessions``); person ``agent`` (one for all dialogs, or one per dialog) is controlled
    by the policy (``None``: the recorded behaviour), the other is the user, whose microphone the
    policies hear. Dialog ``i`` draws the randomness of dialog number ``first_dialog + i``, so
    disjoint ranges give independent dialogs. Each policy gets exactly what it gets alone (the same
    dialogs, its own action draws: one stream per run of dialogs with the same agent, seeded by the
    run's first dialog number, so the dialogs of both roles in one call draw what two calls, one per
    role, would draw); sharing the world only saves time. ``progress`` shows a bar over the dialogs'
    steps. ``reward`` says which events count (the dataset's ``RewardConfig``; default: the user's
    and the mutual ones); ``features`` how the policies hear the user (the ``FeatureConfig`` of the
    dataset they learnt from; default: the default one).
    """
    from tqdm import tqdm

    c = config or SimConfig()
    rw = reward_of(c, reward)
    agents = np.broadcast_to(np.asarray(agent, np.int64), (dialogs,)).copy()
    if not np.isin(agents, (0, 1)).all():
        raise ValueError(f"agent must be 0 or 1 (per dialog), found {agent!r}")
    chosen = [as_policy(p) for p in policies]
    groups = [np.arange(i * dialogs, (i + 1) * dialogs) for i in range(len(chosen))]
    _reset(chosen, groups)
    of_session = list(sessions) if sessions is not None else list(range(c.sessions))
    streams = _deployed_streams(c, chosen, agents, seed, first_dialog, of_session, features)
    draws = _deployed_draws(chosen, agents, seed, first_dialog)
    ce = np.zeros((c.n_steps, streams.world.n), np.int64)
    for k in tqdm(range(c.n_steps), desc="truth: deployed", unit="step", disable=not progress):
        actions = streams.act(chosen, groups, next(draws)) if k else np.zeros(streams.world.n, np.int64)
        ce[k] = streams.advance(actions, rw, hear=k < c.n_steps - 1)
    values = [
        window_values(ce[:, r], config=c, horizon=horizon, gamma=gamma, reward=rw).mean() for r in range(len(ce.T))
    ]
    return np.array(values, np.float64).reshape(len(chosen), dialogs)


def _deployed_streams(
    c: SimConfig,
    chosen: Sequence[SimPolicy | None],
    agents: np.ndarray,
    seed: int,
    first_dialog: int,
    of_session: Sequence[int],
    features: FeatureConfig | None,
) -> _Streams:
    """One world of every policy's copy of the dialogs (policy-major), and the microphone of the rows of
    the policies that listen."""
    from backchannel.sim._people import session_persons

    dialogs, n_pol = len(agents), len(chosen)
    pair_of = [session_persons(c, seed, of_session[i % len(of_session)]) for i in range(dialogs)]
    one: list[np.random.SeedSequence | int] = [
        np.random.SeedSequence([seed, 7, first_dialog + i]) for i in range(dialogs)
    ]
    agent_of = np.tile(agents, n_pol)  # per row
    controlled = np.zeros((n_pol * dialogs, 2), bool)
    acting = np.repeat([p is not None for p in chosen], dialogs)
    controlled[acting, agent_of[acting]] = True
    world = World(c, pair_of * n_pol, one * n_pol, controlled=controlled)
    listening = [i for i, p in enumerate(chosen) if p is not None and p.needs_observation]
    heard = (np.arange(dialogs) + np.array(listening, np.int64)[:, None] * dialogs).ravel()
    microphone = None
    if listening:  # the policies hear the user's microphone through the streaming extractor
        render_seeds = np.stack(
            [np.random.SeedSequence([seed, 9, first_dialog + i]).generate_state(2, np.uint64) for i in range(dialogs)]
        )
        users = 1 - agent_of[heard]
        microphone = UserMicrophone.fresh(
            c, pair_of * len(listening), np.tile(render_seeds, (len(listening), 1)), users, features
        )
    obs = np.zeros((world.n, (features or FeatureConfig()).n_state_features), np.float32)
    return _Streams(world, microphone, obs, 1 - agent_of, np.arange(world.n), heard)


def _deployed_draws(
    chosen: Sequence[SimPolicy | None], agents: np.ndarray, seed: int, first_dialog: int
) -> Iterator[np.ndarray]:
    """Each step's uniforms of every policy's rows: each policy its own, the same as alone, from one generator
    per run of dialogs of one agent (a run's first dialog number 0 keeps the earlier seeds' values)."""
    runs = np.flatnonzero(np.r_[True, agents[1:] != agents[:-1]]).tolist()
    bounds = list(zip(runs, [*runs[1:], len(agents)], strict=True))
    seeds = [[seed, 8] + ([first_dialog + a] if first_dialog + a else []) for a, _ in bounds]
    samplers = [[np.random.default_rng(s) for s in seeds] for _ in chosen]
    while True:
        yield np.concatenate(
            [
                np.concatenate([rng.random(b - a) for rng, (a, b) in zip(mine, bounds, strict=True)])
                if p is not None
                else np.zeros(len(agents))
                for p, mine in zip(chosen, samplers, strict=True)
            ]
        )


def _reset(policies: Sequence[SimPolicy | None], groups: Sequence[np.ndarray]) -> None:
    """Each policy starts as many dialogs as it has rows."""
    for p, g in zip(policies, groups, strict=True):
        if p is not None:
            p.reset(len(g))


@dataclass(frozen=True)
class BranchResult:
    """Ground truth (b) for one policy on one recorded dialog and role."""

    starts: np.ndarray  # (B,) branch steps
    values: np.ndarray  # (B, K) discounted return of each rollout
    recorded: np.ndarray  # (B,) the recorded behaviour's own return from each start

    def estimate(self) -> Estimate:
        """The mean over branch points of the rollout means, with a 95 % interval."""
        return Estimate.of(self.values.mean(axis=1))


def branch_value(
    policy: SimPolicy | None,
    *,
    config: SimConfig | None = None,
    seed: int = 0,
    dialog: int = 0,
    agent: int = 1,
    starts: Sequence[int] | np.ndarray,
    rollouts: int = 4,
    horizon: int = 200,
    gamma: float = 0.99,
    warm_up: int = 40,
) -> BranchResult:
    """(b) Branch rollouts from start points of recorded dialog ``dialog`` of the corpus ``seed`` makes.

    For each start t: the world, its audio and the user's feature extractor are copied from the
    recording at ``t - warm_up``; the agent replays its recorded laughs until t while the policy
    watches (so a recurrent policy has memory); from t the policy laughs for ``horizon`` steps with
    fresh randomness per rollout; then the recorded behaviour model takes over until the reward
    window of the last step has passed. The value is ``sum_k gamma^k pace(t + k)``, pace future-aligned
    and truncated at the dialog end, exactly the quantity step-wise WIS estimates from the recording.
    ``policy=None`` runs the recorded behaviour model from t on (its rollouts average to the
    recording's own value). Several dialogs and policies at once: :func:`branch_values_many` (much faster).
    """
    return branch_values_many(
        [policy],
        config=config,
        seed=seed,
        dialogs=[dialog],
        agent=agent,
        starts=[np.asarray(starts)],
        rollouts=rollouts,
        horizon=horizon,
        gamma=gamma,
        warm_up=warm_up,
    )[0][0]


def branch_values_many(
    policies: Sequence[SimPolicy | object | None],
    *,
    config: SimConfig | None = None,
    seed: int = 0,
    dialogs: Sequence[int],
    agent: int = 1,
    starts: Sequence[Sequence[int] | np.ndarray],
    rollouts: int = 4,
    horizon: int = 200,
    gamma: float = 0.99,
    warm_up: int = 40,
    progress: bool = False,
    reward: RewardConfig | None = None,
    share_streams: bool = True,
    features: FeatureConfig | None = None,
) -> list[list[BranchResult]]:
    """:func:`branch_value` for several dialogs (one vectorised run) and policies at once: one recording
    pass shared by all of them.

    Returns, per policy, one result per dialog. The rollouts of different policies are rows of one
    vectorised world; each policy sees (and is reset for) its own rows only, with the same fresh
    randomness per (start, rollout) as when it runs alone. ``progress`` shows a bar per pass.
    Rollouts with the same history so far share one row of the world, voices and extractor
    (``share_streams=False`` gives every rollout its own from the start: the same values, at several
    times the cost; the tests compare the two). ``features``: how the policies hear the user (the
    ``FeatureConfig`` of the dataset they learnt from; default: the default one).
    """
    c = config or SimConfig()
    rw = reward_of(c, reward)
    chosen = [as_policy(p) for p in policies]
    starts_sorted = [np.asarray(sorted(int(x) for x in st), np.int64) for st in starts]
    for st in starts_sorted:
        if len(st) == 0 or st[0] < warm_up + c.steps(1.0) or st[-1] >= c.n_steps:
            raise ValueError(f"starts must lie in [{warm_up + c.steps(1.0)}, {c.n_steps}), found {st[:1]}..{st[-1:]}")
    watch = any(p is not None and p.needs_observation for p in chosen)
    case = _Case(c, seed, dialogs, agent, rw, warm_up, horizon, progress)
    ears = (features or FeatureConfig()) if watch else None
    recording, snapshots = _record(case, starts_sorted, ears)
    branches = _Branches.of(chosen, starts_sorted, rollouts)
    streams = _branch_streams(case, branches, snapshots, share_streams, ears)
    del snapshots
    _reset(chosen, branches.groups)
    row_ce = _roll_out(case, streams, branches, chosen, recording)
    # returns from each start; before the branch the rollouts retrace the recording exactly
    values = np.array(
        [_truncated_return(row_ce[r, warm_up:], s, c, horizon, gamma, rw) for r, (_, s, _) in enumerate(branches.order)]
    )
    recorded = [
        np.array([_truncated_return(recording.ce[row, t:], int(t), c, horizon, gamma, rw) for t in st])
        for row, st in enumerate(starts_sorted)
    ]
    cuts = np.cumsum([0] + [len(st) * rollouts for st in starts_sorted])
    return [
        [
            BranchResult(st, values[g][a:b].reshape(len(st), rollouts), rec)
            for st, rec, a, b in zip(starts_sorted, recorded, cuts[:-1], cuts[1:], strict=True)
        ]
        for g in branches.groups
    ]


@dataclass(frozen=True)
class _Case:
    """What the stages of the branch truth share: the corpus and its dialogs, the agent, what counts, and the
    steps of a rollout (the recorded warm-up, the policy's horizon, the tail its last reward window reaches)."""

    c: SimConfig
    seed: int
    dialogs: Sequence[int]
    agent: int
    reward: RewardConfig
    warm_up: int
    horizon: int
    progress: bool

    @property
    def steps(self) -> int:
        return self.warm_up + self.horizon + self.reward.window_steps(self.c.step_s)


@dataclass(frozen=True)
class _Recording:
    """The recorded dialogs the branches leave: per dialog and step, the user's counted events and the
    agent's action (its world code)."""

    ce: np.ndarray
    actions: np.ndarray


def _record(
    case: _Case, starts: Sequence[np.ndarray], ears: FeatureConfig | None
) -> tuple[_Recording, dict[tuple[int, int], tuple[World, MicrophoneSnapshot | None]]]:
    """The recordings (all dialogs together), and copies of their world and microphone (None where no
    policy listens: ``ears`` None) at every (dialog row, step) where a branch's warm-up begins."""
    from tqdm import tqdm

    from backchannel.sim._corpus import dialog_ids, render_seeds, world_seed
    from backchannel.sim._people import session_persons

    c, seed, dialogs, agent = case.c, case.seed, case.dialogs, case.agent
    ids = dialog_ids(c)
    pairs = [session_persons(c, seed, ids[d][1]) for d in dialogs]
    recorder = World(c, pairs, [world_seed(seed, d) for d in dialogs])
    seeds = np.stack([render_seeds(seed, d) for d in dialogs])
    listening = UserMicrophone.fresh(c, pairs, seeds, 1 - agent, ears) if ears is not None else None
    wanted: dict[int, list[int]] = {}
    for row, st in enumerate(starts):
        for s in set((st - case.warm_up).tolist()):
            wanted.setdefault(s, []).append(row)
    snapshots: dict[tuple[int, int], tuple[World, MicrophoneSnapshot | None]] = {}
    last = min(c.n_steps, max(int(st[-1]) for st in starts) - case.warm_up + case.steps)
    ce = np.zeros((len(dialogs), c.n_steps), np.int64)
    actions = np.zeros((len(dialogs), c.n_steps), np.int64)
    for k in tqdm(range(last), desc="truth: recordings", unit="step", disable=not case.progress):
        for row in wanted.get(k, []):
            snapshots[(row, k)] = (recorder.copy_rows([row]), None if listening is None else listening.snapshot(row))
        out = recorder.step()
        ce[:, k] = user_events(out, 1 - agent, case.reward)
        actions[:, k] = out.laughing[:, agent] if out.doing is None else out.doing[:, agent]
        if listening is not None:
            listening.hear(out)
    return _Recording(ce, actions), snapshots


@dataclass(frozen=True)
class _Branches:
    """Who the rollouts are: rollout r is ``order[r]`` (dialog row, start, rollout number) of the policy whose
    ``groups`` holds it (policy-major: every policy the same order); ``acting[r]``: a policy, not the
    recorded behaviour, acts on it."""

    order: list[tuple[int, int, int]]
    groups: list[np.ndarray]
    acting: np.ndarray

    @staticmethod
    def of(chosen: Sequence[SimPolicy | None], starts: Sequence[np.ndarray], rollouts: int) -> _Branches:
        one = [(row, int(s), k) for row, st in enumerate(starts) for s in st for k in range(rollouts)]
        groups = [np.arange(i * len(one), (i + 1) * len(one)) for i in range(len(chosen))]
        return _Branches(one * len(chosen), groups, np.repeat([p is not None for p in chosen], len(one)))


def _branch_streams(
    case: _Case,
    branches: _Branches,
    snapshots: dict[tuple[int, int], tuple[World, MicrophoneSnapshot | None]],
    share_streams: bool,
    ears: FeatureConfig | None,
) -> _Streams:
    """The rollouts' world: one row per distinct history, not per rollout. A start's rollouts share one row
    through the warm-up (the behaviour's, policy None, apart: the behaviour model alone retraces the
    recording), and the policies' copies of a rollout share it until their actions part (most rollouts
    of policies that seldom laugh never do); ``share_streams=False``: every rollout its own row. The
    microphone (``ears`` None: none) continues every row's copy of its recording's microphone."""
    order = branches.order
    start_of = {key: i for i, key in enumerate(sorted({(row, s) for row, s, _ in order}))}
    # a row's first key: its start and whether a policy acts (2 x start + acting), then which rollout
    first = np.array([start_of[(row, s)] * 2 + int(a) for (row, s, _), a in zip(order, branches.acting, strict=True)])
    if not share_streams:
        first = first + 2 * len(start_of) * np.arange(len(order))
    rows, slot = np.unique(first, return_inverse=True)
    starts_of = sorted(start_of, key=start_of.__getitem__)
    keys = [(row, s - case.warm_up) for row, s in (starts_of[v % (2 * len(start_of)) // 2] for v in rows)]
    world = World.concat([snapshots[key][0] for key in keys], [np.array([0])] * len(rows))
    world.controlled = np.zeros((len(rows), 2), bool)
    world.controlled[:, case.agent] = rows % 2 == 1
    heard = [m for _, m in (snapshots[key] for key in keys) if m is not None]
    microphone = UserMicrophone.resume(case.c, heard, ears) if ears is not None else None
    obs = np.zeros((len(rows), ears.n_state_features if ears is not None else 0), np.float32)
    return _Streams(world, microphone, obs, np.full(len(rows), 1 - case.agent), slot)


def _roll_out(
    case: _Case, streams: _Streams, branches: _Branches, chosen: Sequence[SimPolicy | None], recording: _Recording
) -> np.ndarray:
    """(rollouts, rollout steps) the user's counted events of every rollout: the agent replays its recorded
    actions through the warm-up while the policies watch, then the policies act for the horizon with
    each rollout's fresh randomness, then the recorded behaviour takes over again."""
    from tqdm import tqdm

    order, groups = branches.order, branches.groups
    dialog_of = np.array([row for row, _, _ in order])
    n_steps = recording.actions.shape[1]
    seed, dialogs, agent, warm_up, horizon = case.seed, case.dialogs, case.agent, case.warm_up, case.horizon
    samplers = [np.random.default_rng([seed, 6, d, agent]) for d in dialogs]
    row_ce = np.zeros((len(order), case.steps), np.int64)
    for j in tqdm(range(case.steps), desc="truth: rollouts", unit="step", disable=not case.progress):
        if j == warm_up:  # each rollout's fresh randomness from here on
            streams.split(np.array([k for _, _, k in order]))
            representative = np.zeros(streams.world.n, np.int64)
            representative[streams.slot] = np.arange(len(order))
            fresh: list[np.random.SeedSequence | int] = [
                np.random.SeedSequence([seed, 5, dialogs[order[r][0]], order[r][1], order[r][2]])
                for r in representative
            ]
            streams.world.reseed(np.arange(streams.world.n), fresh)
        if j < warm_up:
            step_index = streams.world.t[streams.slot]
            actions = recording.actions[dialog_of, np.minimum(step_index, n_steps - 1)]
            if streams.hidden is not None:
                streams.act(chosen, groups, None)
        elif j < warm_up + horizon:
            actions = streams.act(chosen, groups, _same_draws(samplers, groups, dialog_of))
            streams.split(actions)
        else:
            if j == warm_up + horizon:
                streams.world.release(agent)  # the recorded behaviour takes over again
            actions = np.zeros(len(order), np.int64)
        row_ce[:, j] = streams.advance(actions, case.reward, hear=j < warm_up + horizon)
    return row_ce


def _same_draws(
    samplers: Sequence[np.random.Generator], groups: Sequence[np.ndarray], dialog_of: np.ndarray
) -> np.ndarray:
    """(rollouts,) one step's uniforms: each dialog's own, the same for every policy's copy of a rollout."""
    u = np.empty(len(dialog_of))
    for row, rng in enumerate(samplers):
        draws = rng.random(int((dialog_of[groups[0]] == row).sum()))
        for g in groups:
            u[g[dialog_of[g] == row]] = draws
    return u


def _truncated_return(
    future_ce: np.ndarray, t: int, c: SimConfig, horizon: int, gamma: float, reward: RewardConfig
) -> float:
    """sum_k gamma^k pace(t + k) from the CE counts from step t on, truncated at the dialog end."""
    left = max(0, c.n_steps - t)
    counts = np.concatenate([[0], np.cumsum(future_ce[:left])])
    m = min(horizon, left)
    ends = np.minimum(np.arange(m) + reward.window_steps(c.step_s), len(counts) - 1)
    pace = (counts[ends] - counts[:m]) / reward.window_s
    return float(np.dot(gamma ** np.arange(m), pace))
