"""Ground truth for off-policy evaluation: the true values of target policies in the simulated world.

A dataset built from the simulated corpus remembers the corpus it came from; the corpus remembers
the world (``SimConfig`` and seed) that recorded it. So the same windows that the estimators weigh
can be *replayed*: :func:`backchannel.sim.branch_values_many` copies the world at a window's first step,
lets the target policy act (hearing the user's audio through the streaming extractor, the network
stepping its recurrent state) for H steps, and sums the discounted pace that follows. The mean over
a sample of start points estimates the mean over all windows, which is what step-wise WIS claims.

:func:`true_deployed_values` asks the other question, the one a deployment answers: the policy acts
for whole new dialogs between the test session's persons (in both roles), so the user's engagement
follows the policy from the first step, and the mean window value of those dialogs is its worth.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from backchannel.config import FeatureConfig
from backchannel.dataset import Dataset, Trajectory
from backchannel.errors import CheckpointError, DataError, ParameterError
from backchannel.reward import RewardConfig
from backchannel.sim import SimConfig, SimPolicy, branch_values_many, deployed_values_many
from backchannel.sim._corpus import dialog_ids, speaker_ids

__all__ = [
    "TruthJob",
    "SimulatedOrigin",
    "dataset_features",
    "hidden_opportunities",
    "opportunity_open",
    "oracle_behavior",
    "TruthPoints",
    "simulated_origin",
    "true_deployed_values",
    "true_window_values",
    "truth_points",
]


@dataclass(frozen=True)
class SimulatedOrigin:
    """The world that recorded a dataset's corpus."""

    config: SimConfig
    seed: int
    corpus: Path


def simulated_origin(dataset: Dataset) -> SimulatedOrigin:
    """The simulator config and seed behind ``dataset``; a clear error when it is not simulated."""
    path = dataset.manifest.corpus.path
    if not path:
        raise DataError(f"{dataset.path}: the manifest names no corpus; ground truth needs the simulated corpus")
    toml = Path(path) / "corpus.toml"
    if not toml.is_file():
        raise DataError(f"{toml}: not found; ground truth needs the simulated corpus the dataset was built from")
    meta: dict[str, Any] = tomllib.loads(toml.read_text()).get("metadata", {})
    if meta.get("generator") != "backchannel.sim":
        raise DataError(f"{toml}: not a simulated corpus (generator {meta.get('generator')!r}); no ground truth")
    return SimulatedOrigin(SimConfig.from_dict(meta["config"]), int(meta["seed"]), Path(path))


def dataset_features(dataset: Dataset) -> FeatureConfig | None:
    """The feature config that made ``dataset``'s states, the ears its policies are refereed on (None: the
    default, for a dataset made from arrays); a clear error for a manifest whose table is not one."""
    table = (dataset.manifest.config or {}).get("features")
    if not isinstance(table, dict):
        return None
    try:
        return FeatureConfig.from_dict(table)
    except ParameterError as exc:
        raise CheckpointError(f"{dataset.path / 'manifest.json'}: config.features: {exc}") from None


@dataclass(frozen=True)
class TruthPoints:
    """Window starts to replay: per test trajectory, rows (into the dataset) and simulator steps."""

    trajectory: np.ndarray  # (P,) index into the split's trajectories
    row: np.ndarray  # (P,) the window's first row within its trajectory
    step: np.ndarray  # (P,) the simulator step of that row


def truth_points(
    trajectories: Sequence[Trajectory], origin: SimulatedOrigin, *, per_trajectory: int, horizon: int, seed: int = 0
) -> TruthPoints:
    """Evenly spaced, jittered full-window starts in every trajectory (the estimators' ``drop`` windows)."""
    rng = np.random.default_rng(seed)
    warm = 40 + origin.config.steps(1.0)
    tj, rows, steps = [], [], []
    for i, t in enumerate(trajectories):
        lo = max(0, warm - t.first_step)
        hi = t.length - horizon  # a full window: its first row at most length - H
        if hi <= lo:
            continue
        edges = np.linspace(lo, hi, per_trajectory + 1)
        picks = np.unique(np.minimum(hi, (edges[:-1] + rng.random(per_trajectory) * np.diff(edges)).astype(np.int64)))
        tj.append(np.full(len(picks), i))
        rows.append(picks)
        steps.append(picks + t.first_step)
    if not tj:
        raise DataError("no test trajectory is long enough for a ground-truth window")
    return TruthPoints(np.concatenate(tj), np.concatenate(rows), np.concatenate(steps))


@dataclass(frozen=True)
class _Place:
    """Where a trajectory sits in the simulated corpus."""

    dialog: int  # index into dialog_ids(config)
    session: int
    agent: int  # which of the session's two persons plays the agent


def _places(trajectories: Sequence[Trajectory], config: SimConfig) -> list[_Place]:
    """Each trajectory's dialog, session and agent role; a clear error for one the corpus lacks."""
    ids = {name: (i, session) for i, (name, session) in enumerate(dialog_ids(config))}
    places = []
    for t in trajectories:
        if t.dialog not in ids:
            raise DataError(f"trajectory {t.dialog!r} is not a dialog of this simulated corpus")
        index, session = ids[t.dialog]
        speakers = speaker_ids(session)
        if t.agent not in speakers:
            raise DataError(f"trajectory {t.dialog!r}: agent {t.agent!r} is not one of {speakers}")
        places.append(_Place(index, session, speakers.index(t.agent)))
    return places


def true_window_values(
    policies: Sequence[SimPolicy | None],
    trajectories: Sequence[Trajectory],
    points: TruthPoints,
    origin: SimulatedOrigin,
    *,
    rollouts: int = 2,
    horizon: int = 200,
    gamma: float = 0.99,
    progress: bool = False,
    reward: RewardConfig | None = None,
    workers: int = 1,
    features: FeatureConfig | None = None,
) -> np.ndarray:
    """(policies, P, rollouts): the true value of each rollout of each point's window (None: the recorded behaviour).

    All policies share one replay of the recordings (``branch_values_many``); ``reward`` is the
    dataset's reward config, so the truth counts the events the estimators see, and ``features`` its
    feature config (:func:`dataset_features`), so the policies hear what they learnt on. The two roles (which
    person is the agent) replay independently, on up to ``workers`` processes; the values do not
    depend on the worker count.
    """
    sim_policies = list(policies)
    values = np.full((len(policies), len(points.step), rollouts), np.nan)
    places = _places(trajectories, origin.config)
    by_agent: dict[int, list[int]] = {}
    for i in np.unique(points.trajectory):
        by_agent.setdefault(places[int(i)].agent, []).append(int(i))
    jobs = []
    for agent, members in by_agent.items():
        kwargs = {
            "config": origin.config,
            "seed": origin.seed,
            "dialogs": [places[i].dialog for i in members],
            "agent": agent,
            "starts": [points.step[points.trajectory == i] for i in members],
            "rollouts": rollouts,
            "horizon": horizon,
            "gamma": gamma,
            "progress": progress,
            "reward": reward,
            "features": features,
        }
        jobs.append((members, kwargs))
    outputs = _run_jobs(branch_values_many, sim_policies, [kw for _, kw in jobs], workers)
    for (members, _), per_policy in zip(jobs, outputs, strict=True):
        for k, results in enumerate(per_policy):
            for i, result in zip(members, results, strict=True):
                mask = points.trajectory == i
                order = np.argsort(points.step[mask], kind="stable")
                v = np.empty((mask.sum(), rollouts))
                v[order] = result.values
                values[k, mask] = v
    return values


def _job(function: Callable[..., Any], policies: Sequence[SimPolicy | None], kwargs: dict[str, Any]) -> Any:
    import torch

    torch.set_num_threads(1)
    return function(policies, **kwargs)


def _run_jobs(
    function: Callable[..., Any], policies: Sequence[SimPolicy | None], jobs: list[dict[str, Any]], workers: int
) -> list[Any]:
    """``function(policies, **job)`` for every job: in this process, or on up to ``workers`` spawned ones."""
    from backchannel._workers import in_parallel, worker_pool

    n = max(1, min(workers, len(jobs)))
    if not in_parallel(n) or not jobs:
        return [function(policies, **job) for job in jobs]
    with worker_pool(n) as pool:
        futures = [pool.submit(_job, function, policies, {**job, "progress": False}) for job in jobs]
        return [f.result() for f in futures]


def true_deployed_values(
    make_policies: Callable[[], Sequence[SimPolicy | None]],
    trajectories: Sequence[Trajectory],
    origin: SimulatedOrigin,
    *,
    dialogs: int = 4,
    horizon: int = 200,
    gamma: float = 0.99,
    progress: bool = False,
    reward: RewardConfig | None = None,
    features: FeatureConfig | None = None,
) -> np.ndarray:
    """(policies, 2 x sessions x dialogs): each policy deployed over whole new dialogs (None: the behaviour).

    ``make_policies`` makes the simulator policies (as evaluated, or acting on their choice alone).
    Both roles run as rows of one world in this process: a world's step costs mostly the same for
    twice the rows, so one world beats two processes of one world each on the same cores.

    The dialogs are between the persons of the sessions that ``trajectories`` come from (a fold's
    test sessions), ``dialogs`` per session with the policy as each person in turn; they are new
    dialogs (randomness the corpus never used), the same ones for every policy, so differences
    between policies are paired. ``reward`` and ``features``: as :func:`true_window_values` takes them.
    """
    sessions = sorted({place.session for place in _places(trajectories, origin.config)})
    if not sessions:
        raise DataError("no trajectories to take the test sessions from")
    n = dialogs * len(sessions)
    # the two roles get independent dialogs, the agent's own n dialogs each
    return deployed_values_many(
        list(make_policies()),
        config=origin.config,
        dialogs=2 * n,
        seed=origin.seed,
        horizon=horizon,
        gamma=gamma,
        sessions=sessions,
        agent=[0] * n + [1] * n,
        progress=progress,
        reward=reward,
        features=features,
    )


def hidden_opportunities(trajectory: Trajectory, origin: SimulatedOrigin) -> np.ndarray:
    """(M, 2) [start, end) steps of the user's opportunities in the trajectory's dialog (the corpus's hidden truth)."""
    place = _places([trajectory], origin.config)[0]
    path = origin.corpus / "_hidden" / f"{trajectory.dialog}.npz"
    if not path.is_file():
        raise DataError(f"{path}: not found; the oracle needs the simulated corpus's hidden truth")
    with np.load(path) as data:
        opportunities = np.asarray(data["opportunities"]).reshape(-1, 4)
    user = 1 - place.agent
    mine = opportunities[opportunities[:, 0] == user]
    return np.asarray(mine[:, 1:3], np.int64)


def oracle_behavior(trajectories: Sequence[Trajectory], actions: np.ndarray, origin: SimulatedOrigin) -> np.ndarray:
    """The recorded behaviour's true pi_b(laugh | history) at every row of ``trajectories`` (concatenated)."""
    from backchannel.sim import behavior_laugh_propensity

    out = []
    offset = 0
    for t in trajectories:
        opp = hidden_opportunities(t, origin)
        a = actions[offset : offset + t.length]
        out.append(behavior_laugh_propensity(origin.config, opp[:, 0], a, first_step=t.first_step))
        offset += t.length
    return np.concatenate(out)


def opportunity_open(trajectories: Sequence[Trajectory], origin: SimulatedOrigin) -> np.ndarray:
    """(rows,) bool: the user's opportunity is open at the row's step (what the oracle policy sees)."""
    out = []
    for t in trajectories:
        steps = t.first_step + np.arange(t.length)
        is_open = np.zeros(t.length, bool)
        for start, end in hidden_opportunities(t, origin):
            is_open |= (steps >= start) & (steps < end)
        out.append(is_open)
    return np.concatenate(out)


def _window_and_deployed(
    window: Sequence[SimPolicy | None] | None,
    deployed: Sequence[Sequence[SimPolicy | None]],
    trajectories: Sequence[Trajectory],
    points: TruthPoints,
    origin: SimulatedOrigin,
    *,
    rollouts: int,
    dialogs: int,
    **common: Any,
) -> tuple[np.ndarray | None, list[np.ndarray]]:
    """The window truth of ``window`` (None: not wanted) and the deployed truth of each list in ``deployed``;
    ``common``: horizon, gamma, progress, reward and features, as both take them."""
    v = None
    if window is not None:
        v = true_window_values(window, trajectories, points, origin, rollouts=rollouts, **common)
    d = [
        true_deployed_values(partial(list, policies), trajectories, origin, dialogs=dialogs, **common)
        for policies in deployed
    ]
    return v, d


class TruthJob:
    """The window and deployed truths of a fold's policies, computed in this process or in one beside it.

    ``background=True`` starts them at once in a spawned process of one thread, so that the
    evaluation's own work (the behaviour policy, fitted-Q evaluation, the estimators) runs meanwhile;
    :meth:`result` waits for them. ``beside=True`` (with nothing else to do meanwhile) splits the job
    over two cores: the last deployed list in such a process, the window truth and the other lists in
    :meth:`result`. The values are the same wherever they are computed (the
    simulator's randomness is its own, seeded per dialog and window). An evaluation that fails
    first stops the process (:meth:`close`). With nothing to replay no process is started. ``settings``:
    rollouts, dialogs, horizon, gamma, reward, features and progress, as the two truths take them.
    """

    def __init__(
        self,
        window: Sequence[SimPolicy | None] | None,
        deployed: Sequence[Sequence[SimPolicy | None]],
        trajectories: Sequence[Trajectory],
        points: TruthPoints,
        origin: SimulatedOrigin,
        *,
        background: bool = False,
        beside: bool = False,
        **settings: Any,
    ) -> None:
        rest = (trajectories, points, origin)
        self._here: tuple[Any, ...] | None = (window, deployed, *rest)
        self._kwargs = settings
        self._pool: Any = None
        self._pending: Any = None
        if background and (window is not None or deployed):
            self._start((window, deployed, *rest))
            self._here = None
        elif beside and deployed and (window is not None or len(deployed) > 1):  # work left for here too
            self._start((None, deployed[-1:], *rest))
            self._here = (window, deployed[:-1], *rest)

    def _start(self, args: tuple[Any, ...]) -> None:
        import multiprocessing
        import os

        from backchannel._workers import pool_worker

        self._pool = multiprocessing.get_context("spawn").Pool(1, initializer=pool_worker, initargs=(os.getpid(),))
        self._pending = self._pool.apply_async(_window_and_deployed, args, self._kwargs)

    def result(self) -> tuple[np.ndarray | None, list[np.ndarray]]:
        """(window values or None, deployed values per list), as from :func:`true_window_values` and so on."""
        try:
            v, d = (None, []) if self._here is None else _window_and_deployed(*self._here, **self._kwargs)
            if self._pool is None:
                return v, d
            w, e = self._pending.get()
        except BaseException:
            self.close()
            raise
        self._pool.close()
        self._pool.join()
        self._pool = None
        return (w if v is None else v), d + e

    def close(self) -> None:
        """Stop the background process, if any is left (its work is lost)."""
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None
