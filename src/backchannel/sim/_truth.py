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
from collections.abc import Sequence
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
    "branch_values",
    "branch_values_many",
    "deployed_value",
    "deployed_values",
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
    ce: np.ndarray,
    *,
    config: SimConfig,
    horizon: int = 200,
    gamma: float = 0.99,
    reward: RewardConfig | None = None,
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
    return Estimate.of(deployed_values(policy, config=config, dialogs=dialogs, seed=seed, horizon=horizon, gamma=gamma))


def deployed_values(
    policy: SimPolicy | None,
    *,
    config: SimConfig | None = None,
    dialogs: int = 40,
    seed: int = 0,
    horizon: int = 200,
    gamma: float = 0.99,
    sessions: Sequence[int] | None = None,
    agent: int = 1,
    first_dialog: int = 0,
    reward: RewardConfig | None = None,
    features: FeatureConfig | None = None,
) -> np.ndarray:
    """Per dialog, the mean window value of ``policy`` deployed (see :func:`deployed_value`).

    The same ``seed`` gives the same dialogs (persons and random numbers) for every policy, so
    differences between policies are paired: compare them with :meth:`Estimate.of` of the
    differences, whose intervals are far narrower than those of the values themselves."""
    values: np.ndarray = deployed_values_many(
        [policy],
        config=config,
        dialogs=dialogs,
        seed=seed,
        horizon=horizon,
        gamma=gamma,
        sessions=sessions,
        agent=agent,
        first_dialog=first_dialog,
        reward=reward,
        features=features,
    )[0]
    return values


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
    """(policies, dialogs): :func:`deployed_values` of several policies, run as rows of one world.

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
    n_pol = len(chosen)
    rows = n_pol * dialogs
    of_session = list(sessions) if sessions is not None else list(range(c.sessions))
    from backchannel.sim._people import session_persons

    pair_of = [session_persons(c, seed, of_session[i % len(of_session)]) for i in range(dialogs)]
    persons = pair_of * n_pol
    one: list[np.random.SeedSequence | int] = [
        np.random.SeedSequence([seed, 7, first_dialog + i]) for i in range(dialogs)
    ]
    seeds = one * n_pol
    groups = [np.arange(i * dialogs, (i + 1) * dialogs) for i in range(n_pol)]
    agent_of = np.tile(agents, n_pol)  # per row
    users = 1 - agent_of
    controlled = np.zeros((rows, 2), bool)
    for i, p in enumerate(chosen):
        if p is not None:
            controlled[groups[i], agent_of[groups[i]]] = True
            p.reset(dialogs)
    world = World(c, persons, seeds, controlled=controlled)
    # each policy its own action draws, the same as alone, per run of dialogs of one agent (a run's
    # first dialog number 0 keeps the earlier seeds' values)
    runs = np.flatnonzero(np.r_[True, agents[1:] != agents[:-1]])
    bounds = list(zip(runs, [*runs[1:], dialogs], strict=True))
    samplers = [
        [np.random.default_rng([seed, 8] + ([first_dialog + a] if first_dialog + a else [])) for a, _ in bounds]
        for _ in chosen
    ]
    ce = np.zeros((c.n_steps, rows), np.int64)
    listening = [i for i, p in enumerate(chosen) if p is not None and p.needs_observation]
    heard = np.concatenate([groups[i] for i in listening]) if listening else np.zeros(0, np.int64)
    microphone = None
    if listening:  # the policies hear the user's microphone through the streaming extractor
        render_seeds = np.stack(
            [np.random.SeedSequence([seed, 9, first_dialog + i]).generate_state(2, np.uint64) for i in range(dialogs)]
        )
        microphone = UserMicrophone.fresh(
            c, pair_of * len(listening), np.tile(render_seeds, (len(listening), 1)), users[heard], features
        )
    obs = np.zeros((rows, (features or FeatureConfig()).n_state_features), np.float32)
    hidden = world.step(np.zeros(rows, np.int64))
    ce[0] = user_events(hidden, users, rw)
    for k in tqdm(range(1, c.n_steps), desc="truth: deployed", unit="step", disable=not progress):
        if microphone is not None:
            states, ready = microphone.hear(_rows(hidden, heard))
            obs[heard[ready]] = states[ready]
        actions = np.zeros(rows, np.int64)
        t = world.t.copy()
        for i, p in enumerate(chosen):
            if p is None:
                continue
            g = groups[i]
            view = PolicyView(obs[g] if p.needs_observation else None, _rows(hidden, g), users[g], t[g])
            draws = np.concatenate([sampler.random(b - a) for sampler, (a, b) in zip(samplers[i], bounds, strict=True)])
            actions[g] = draw_actions(p, view, draws)
        hidden = world.step(actions)
        ce[k] = user_events(hidden, users, rw)
    values = np.array(
        [window_values(ce[:, r], config=c, horizon=horizon, gamma=gamma, reward=rw).mean() for r in range(rows)],
        np.float64,
    )
    return values.reshape(n_pol, dialogs)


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
    recording's own value). Several dialogs at once: :func:`branch_values` (much faster).
    """
    return branch_values(
        policy,
        config=config,
        seed=seed,
        dialogs=[dialog],
        agent=agent,
        starts=[np.asarray(starts)],
        rollouts=rollouts,
        horizon=horizon,
        gamma=gamma,
        warm_up=warm_up,
    )[0]


def branch_values(
    policy: SimPolicy | None,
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
    features: FeatureConfig | None = None,
) -> list[BranchResult]:
    """:func:`branch_value` for several dialogs in one vectorised run; one result per dialog (``features``:
    as :func:`branch_values_many` takes it)."""
    return branch_values_many(
        [policy],
        config=config,
        seed=seed,
        dialogs=dialogs,
        agent=agent,
        starts=starts,
        rollouts=rollouts,
        horizon=horizon,
        gamma=gamma,
        warm_up=warm_up,
        features=features,
    )[0]


def _rows(out: StepOut, rows: np.ndarray) -> StepOut:
    fields = (getattr(out, f.name) for f in dataclasses.fields(StepOut))
    return StepOut(*(None if x is None else x[rows] for x in fields))  # type: ignore[arg-type]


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
    """:func:`branch_values` for several policies at once: one recording pass shared by all of them.

    Returns, per policy, one result per dialog. The rollouts of different policies are rows of one
    vectorised world; each policy sees (and is reset for) its own rows only, with the same fresh
    randomness per (start, rollout) as when it runs alone. ``progress`` shows a bar per pass.
    Rollouts with the same history so far share one row of the world, voices and extractor
    (``share_streams=False`` gives every rollout its own from the start: the same values, at several
    times the cost; the tests compare the two). ``features``: how the policies hear the user (the
    ``FeatureConfig`` of the dataset they learnt from; default: the default one).
    """

    from tqdm import tqdm

    from backchannel.sim._corpus import dialog_ids, render_seeds, world_seed
    from backchannel.sim._people import session_persons

    c = config or SimConfig()
    rw = reward_of(c, reward)
    chosen = [as_policy(p) for p in policies]
    user = 1 - agent
    ids = dialog_ids(c)
    starts_sorted = [np.asarray(sorted(int(x) for x in st), np.int64) for st in starts]
    for st in starts_sorted:
        if len(st) == 0 or st[0] < warm_up + c.steps(1.0) or st[-1] >= c.n_steps:
            raise ValueError(f"starts must lie in [{warm_up + c.steps(1.0)}, {c.n_steps}), found {st[:1]}..{st[-1:]}")
    n_dialogs = len(dialogs)
    pairs = [session_persons(c, seed, ids[d][1]) for d in dialogs]
    watch = any(p is not None and p.needs_observation for p in chosen)
    tail = rw.window_steps(c.step_s)

    # 1. the recordings (all dialogs together), with snapshots where the branches begin
    recorder = World(c, pairs, [world_seed(seed, d) for d in dialogs])
    seeds = np.stack([render_seeds(seed, d) for d in dialogs])
    listening = UserMicrophone.fresh(c, pairs, seeds, user, features) if watch else None
    wanted: dict[int, list[int]] = {}
    for row, st in enumerate(starts_sorted):
        for s in set((st - warm_up).tolist()):
            wanted.setdefault(s, []).append(row)
    snapshots: dict[tuple[int, int], World] = {}
    heard: dict[tuple[int, int], MicrophoneSnapshot] = {}
    last = min(c.n_steps, max(int(st[-1]) for st in starts_sorted) + horizon + tail)
    ce = np.zeros((n_dialogs, c.n_steps), np.int64)
    laughing = np.zeros((n_dialogs, c.n_steps), np.int64)  # the agent's recorded action codes
    for k in tqdm(range(last), desc="truth: recordings", unit="step", disable=not progress):
        for row in wanted.get(k, []):
            snapshots[(row, k)] = recorder.copy_rows([row])
            if listening is not None:
                heard[(row, k)] = listening.snapshot(row)
        out = recorder.step()
        ce[:, k] = user_events(out, user, rw)
        laughing[:, k] = out.laughing[:, agent] if out.doing is None else out.doing[:, agent]
        if listening is not None:
            listening.hear(out)

    # 2. all rollouts of all branches of all dialogs at once. A *rollout* is a (policy, start, rollout)
    # row; the world, the voices and the extractor hold one *stream* row per distinct history instead:
    # rows fed the same actions from the same state are the same row, so a start's rollouts share one
    # stream through the warm-up, and the policies' copies of a rollout share it until their actions
    # part (most rollouts of policies that seldom laugh never do). ``slot`` maps rollouts to streams.
    one_policy = [(row, int(s), k) for row, st in enumerate(starts_sorted) for s in st for k in range(rollouts)]
    order = one_policy * len(chosen)
    policy_of = np.repeat(np.arange(len(chosen)), len(one_policy))
    groups = [np.flatnonzero(policy_of == i) for i in range(len(chosen))]
    # rows of the behaviour (policy None) stay with the behaviour model, which alone retraces the recording
    acting = np.array([chosen[i] is not None for i in policy_of], bool)
    start_of = {key: i for i, key in enumerate(sorted({(row, s) for row, s, _ in one_policy}))}
    # a stream's first key: its start and whether a policy acts (2 x start + acting), then which rollout
    first = np.array([start_of[(row, s)] * 2 + int(a) for (row, s, _), a in zip(order, acting, strict=True)])
    if not share_streams:
        first = first + 2 * len(start_of) * np.arange(len(order))  # every rollout its own stream
    streams, slot = np.unique(first, return_inverse=True)
    starts_of = sorted(start_of, key=start_of.__getitem__)
    keys = [(row, s - warm_up) for row, s in (starts_of[v % (2 * len(start_of)) // 2] for v in streams)]
    one = [np.array([0])] * len(streams)
    world = World.concat([snapshots[key] for key in keys], one)
    world.controlled = np.zeros((len(streams), 2), bool)
    world.controlled[:, agent] = streams % 2 == 1
    # one microphone continues every stream's copy of its recording's microphone
    microphone = UserMicrophone.resume(c, [heard[key] for key in keys], listening.features) if listening else None
    del snapshots, heard
    obs = np.zeros((len(streams), (features or FeatureConfig()).n_state_features), np.float32)
    hidden: StepOut | None = None

    def split(by: np.ndarray) -> None:
        """Fork every stream whose rollouts now differ in ``by`` (small non-negative ints per rollout)."""
        nonlocal slot, obs, hidden
        width = int(by.max()) + 1
        pairs, inverse = np.unique(slot * width + by, return_inverse=True)
        parent = pairs // width
        keeps = np.r_[True, parent[1:] != parent[:-1]]  # a stream's first value keeps its row
        if keeps.all():
            return
        forks = parent[~keeps]
        target = parent.copy()
        target[~keeps] = world.n + np.arange(len(forks))
        world.fork(forks)
        if microphone is not None:
            microphone.fork(forks)
        obs = np.concatenate([obs, obs[forks]])
        if hidden is not None:
            hidden = _rows(hidden, np.r_[np.arange(len(hidden.ce)), forks])
        slot = target[inverse]

    for i, p in enumerate(chosen):
        if p is not None:
            p.reset(len(groups[i]))
    dialog_of = np.array([row for row, _, _ in order])
    samplers = [np.random.default_rng([seed, 6, d, agent]) for d in dialogs]
    row_ce = np.zeros((len(order), warm_up + horizon + tail), np.int64)
    users = np.full(len(order), user)
    for j in tqdm(range(warm_up + horizon + tail), desc="truth: rollouts", unit="step", disable=not progress):
        if j == warm_up:  # each rollout's fresh randomness from here on
            split(np.array([k for _, _, k in order]))
            representative = np.zeros(world.n, np.int64)
            representative[slot] = np.arange(len(order))
            fresh: list[np.random.SeedSequence | int] = [
                np.random.SeedSequence([seed, 5, dialogs[order[r][0]], order[r][1], order[r][2]])
                for r in representative
            ]
            world.reseed(np.arange(world.n), fresh)
        step_index = world.t[slot]
        if j < warm_up:
            actions = laughing[dialog_of, np.minimum(step_index, c.n_steps - 1)].astype(np.int64)
            if hidden is not None:
                for i, p in enumerate(chosen):  # policies watch the prefix (recurrent memory, the laugh gate)
                    if p is not None:
                        g, at = groups[i], slot[groups[i]]
                        seen = obs[at] if p.needs_observation else None
                        p(PolicyView(seen, _rows(hidden, at), users[g], step_index[g]))
        elif j < warm_up + horizon:
            u = np.empty(len(order))
            for row, rng in enumerate(samplers):  # the same draws for every policy's copy of a rollout
                draws = rng.random(int((dialog_of[groups[0]] == row).sum()))
                for g in groups:
                    u[g[dialog_of[g] == row]] = draws
            actions = np.zeros(len(order), np.int64)
            for i, p in enumerate(chosen):
                if p is None:
                    continue
                g, at = groups[i], slot[groups[i]]
                assert hidden is not None
                view = PolicyView(obs[at] if p.needs_observation else None, _rows(hidden, at), users[g], step_index[g])
                actions[g] = draw_actions(p, view, u[g])
            split(actions)
        else:
            if j == warm_up + horizon:
                world.release(agent)  # the recorded behaviour takes over again
            actions = np.zeros(len(order), np.int64)
        stream_actions = np.zeros(world.n, np.int64)
        stream_actions[slot] = actions
        out = world.step(stream_actions)
        hidden = out
        row_ce[:, j] = np.where(step_index < c.n_steps, user_events(out, user, rw)[slot], 0)
        if microphone is not None and j < warm_up + horizon:
            states, ready = microphone.hear(out)
            obs[ready] = states[ready]

    # 3. returns from each start; before the branch the rollouts retrace the recording exactly
    values = np.array(
        [_truncated_return(row_ce[r, warm_up:], s, c, horizon, gamma, rw) for r, (_, s, _) in enumerate(order)]
    )
    recorded = [
        np.array([_truncated_return(ce[row, t:], int(t), c, horizon, gamma, rw) for t in st])
        for row, st in enumerate(starts_sorted)
    ]
    everything = []
    for i in range(len(chosen)):
        mine = values[groups[i]]
        results = []
        offset = 0
        for row, st in enumerate(starts_sorted):
            n = len(st) * rollouts
            results.append(
                BranchResult(
                    starts=st, values=mine[offset : offset + n].reshape(len(st), rollouts), recorded=recorded[row]
                )
            )
            offset += n
        everything.append(results)
    return everything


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
