"""Minibatches from the stored batch: shuffled tuples (feed-forward nets) or windows of L steps (recurrent).

A trajectory's last row has no next state (the dialog ended): it is never the first half of a tuple.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from backchannel.dataset import Dataset, Trajectory, take_rows
from backchannel.errors import ParameterError

__all__ = ["Batch", "DecisionSampler", "SequenceSampler", "TupleSampler", "decision_transitions", "gather_tuples"]


@dataclass
class Batch:
    """States (B, 209) or (B, L + 1, 209) with the next state last; actions and rewards (B[, L]);
    ``mask`` (B[, L]) marks the rows that count in the loss (burn-in steps do not)."""

    states: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    mask: torch.Tensor
    discount: torch.Tensor | None = None
    """(B,) the discount of each tuple's next state (decision transitions: gamma ** steps); None: gamma"""

    def to(self, device: torch.device) -> Batch:
        """The batch on ``device`` (itself when already there)."""
        if device.type == "cpu":
            return self
        states, actions, rewards, mask = (
            t.to(device, non_blocking=True) for t in (self.states, self.actions, self.rewards, self.mask)
        )
        discount = None if self.discount is None else self.discount.to(device, non_blocking=True)
        return Batch(states, actions, rewards, mask, discount)


class TupleSampler:
    """Uniformly random tuples (s, a, r, s') from the given trajectories (experience replay)."""

    def __init__(self, dataset: Dataset, trajectories: list[Trajectory], batch: int) -> None:
        self.dataset = dataset
        self.rows = np.concatenate([np.arange(t.offset, t.offset + t.length - 1) for t in trajectories])
        self.batch = batch

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """The rows (B,) of the tuples :meth:`sample` draws with ``rng`` (s at a row, s' at the next);
        a stack gathers the rows of all its runs at once (:func:`gather_tuples`)."""
        return np.sort(self.rows[rng.integers(len(self.rows), size=self.batch)])

    def sample(self, rng: np.random.Generator) -> Batch:
        rows = self.draw(rng)
        return _tuples(self.dataset, rows, rows + 1, np.asarray(self.dataset.rewards[rows], np.float32))


def _tuples(
    dataset: Dataset, rows: np.ndarray, next_rows: np.ndarray, rewards: np.ndarray, discount: np.ndarray | None = None
) -> Batch:
    """The batch of tuples (s at ``rows``, s' at ``next_rows``) with their ``rewards`` (and ``discount``)."""
    both = np.stack([rows, next_rows], axis=1)
    states = np.asarray(dataset.states[both.ravel()]).reshape(len(rows), 2, -1)
    return Batch(
        torch.from_numpy(states),
        torch.from_numpy(np.asarray(dataset.actions[rows], np.int64)),
        torch.from_numpy(rewards),
        torch.ones(len(rows), dtype=torch.bool),
        None if discount is None else torch.from_numpy(discount),
    )


def gather_tuples(dataset: Dataset, rows: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tuples at ``rows`` (R, B) of several runs in one gather: states into ``states`` (R, 2, B, 209),
    s then s'; returns the actions (R, B) and rewards (R, B)."""
    both = np.stack([rows, rows + 1], axis=1)  # (R, 2, B)
    take_rows(dataset.states, both.reshape(-1), out=states.reshape(both.size, -1))
    return _plain(dataset.actions)[rows].astype(np.int64), _plain(dataset.rewards)[rows].astype(np.float32)


def _plain(array: Any) -> Any:
    """A memory map as a plain array view (the same pages, without np.memmap's per-index overhead);
    anything else (:class:`~backchannel.dataset.ShardedRows`, an array) as it is."""
    return array.view(np.ndarray) if isinstance(array, np.memmap) else array


class SequenceSampler:
    """Windows of ``length`` steps (and the state after them) from random starts of random trajectories.

    The recurrent net starts each window from a zero state; the first ``burn_in`` steps only warm it up.
    """

    def __init__(
        self, dataset: Dataset, trajectories: list[Trajectory], batch: int, length: int, burn_in: int = 0
    ) -> None:
        self.dataset = dataset
        self.trajectories = [t for t in trajectories if t.length > length + 1]
        if not self.trajectories:
            longest = max((t.length for t in trajectories), default=0)
            raise ParameterError(
                f"{dataset.path}: seq_len={length}: expected a training trajectory longer than {length + 1} steps, "
                f"found the longest of {longest}; choose a shorter --seq-len"
            )
        self.batch, self.length, self.burn_in = batch, length, burn_in

    def _draw(self, rng: np.random.Generator) -> np.ndarray:
        picks = rng.integers(len(self.trajectories), size=self.batch)
        starts = np.array(
            [self.trajectories[p].offset + rng.integers(self.trajectories[p].length - self.length) for p in picks]
        )
        rows: np.ndarray = starts[:, None] + np.arange(self.length + 1)[None, :]
        return rows

    def sample_into(self, rng: np.random.Generator, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The batch :meth:`sample` would draw with ``rng``, its states written into ``states``
        (B, L + 1, 209; one run's slice of a stack's buffer, possibly a strided view); returns the
        actions and rewards (B, L)."""
        rows = self._draw(rng)
        order = np.argsort(rows.ravel())
        window, step = np.divmod(order, rows.shape[1])  # ``states`` may be a strided (time-major) view
        states[window, step] = _plain(self.dataset.states)[rows.ravel()[order]]
        return (
            _plain(self.dataset.actions)[rows[:, :-1]].astype(np.int64),
            _plain(self.dataset.rewards)[rows[:, :-1]].astype(np.float32),
        )

    def sample(self, rng: np.random.Generator) -> Batch:
        states = np.empty((self.batch, self.length + 1, self.dataset.states.shape[1]), np.float32)
        actions, rewards = self.sample_into(rng, states)
        mask = torch.ones(self.batch, self.length, dtype=torch.bool)
        mask[:, : self.burn_in] = False
        return Batch(torch.from_numpy(states), torch.from_numpy(actions), torch.from_numpy(rewards), mask)


def decision_transitions(
    actions: np.ndarray, rewards: np.ndarray, lengths: np.ndarray, gamma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The semi-MDP of the bout action model over concatenated trajectories: (rows, next rows, R, discounts).

    A policy acts only where no bout lasts (a *decision* row). Waiting (action 0) leads to the next row;
    starting a bout of kind k runs its whole length L and leads to the row after it, with the reward
    accumulated over the bout, R = sum_{i<L} gamma^i r_{t+i}, and the discount gamma^L. A decision whose
    successor lies past its trajectory's end (truncated, never terminal) is left out.
    """
    from scipy.signal import lfilter  # a discounted sum as a linear filter (not needed at import)

    a = np.asarray(actions, np.int64)
    r = np.asarray(rewards, np.float64)
    out_rows, out_next, out_r, out_d = [], [], [], []
    offset = 0
    for n in np.asarray(lengths, np.int64):
        n = int(n)
        code, reward = a[offset : offset + n], r[offset : offset + n]
        # G[i] = sum_j gamma^j r[i + j] to the trajectory's end; the bout's return is G[t] - gamma^L G[t + L]
        g = np.zeros(n + 1)
        g[:n] = lfilter([1.0], [1.0, -gamma], reward[::-1])[::-1]  # g[i] = r[i] + gamma g[i + 1]
        change = np.flatnonzero(np.diff(code) != 0) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [n]])
        run_end = np.repeat(ends, ends - starts)  # for every row, the end of the run of equal codes it is in
        first = np.repeat(starts, ends - starts) == np.arange(n)
        decision = (code == 0) | first  # waiting rows, and the onset of every bout
        nxt = np.where(code == 0, np.arange(n) + 1, run_end)
        keep = np.flatnonzero(decision & (nxt < n))
        steps = nxt[keep] - keep
        out_rows.append(offset + keep)
        out_next.append(offset + nxt[keep])
        out_r.append(g[keep] - gamma**steps * g[nxt[keep]])
        out_d.append(gamma**steps)
        offset += n
    cat = np.concatenate
    return cat(out_rows), cat(out_next), cat(out_r).astype(np.float32), cat(out_d).astype(np.float32)


class DecisionSampler:
    """Uniformly random decision transitions (s_t, a_t, R, gamma^L, s_{t+L}) of :func:`decision_transitions`.

    Q then values *starting* a bout (its whole length) against waiting one step, the quantity a policy
    of onsets needs; per-step tuples instead value each 25 ms of a bout already decided, and their
    bootstrap pretends the agent could switch kinds in the middle of one.
    """

    def __init__(self, dataset: Dataset, trajectories: list[Trajectory], batch: int, gamma: float) -> None:
        self.dataset = dataset
        rows = Dataset.rows(trajectories)
        lengths = np.array([t.length for t in trajectories])
        local, nxt, self.returns, self.discounts = decision_transitions(
            np.asarray(dataset.actions[rows]), np.asarray(dataset.rewards[rows]), lengths, gamma
        )
        self.rows, self.next_rows = rows[local], rows[nxt]
        if len(self.rows) == 0:
            raise ParameterError("DecisionSampler: no decision transition in the training split")
        self.batch = batch

    def sample(self, rng: np.random.Generator) -> Batch:
        pick = np.sort(rng.integers(len(self.rows), size=self.batch))
        return _tuples(self.dataset, self.rows[pick], self.next_rows[pick], self.returns[pick], self.discounts[pick])
