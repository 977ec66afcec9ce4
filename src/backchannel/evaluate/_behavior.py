"""The behavior policy pi_b(laugh | s): k nearest neighbours over the training states, smoothed, and its calibration.

Importance sampling divides by pi_b(a | s), so pi_b must be estimated, and never be 0 or 1. Following the
paper (and Raghu et al., 2018) it is the fraction of laughs among the k training states nearest to ``s``,
found by approximate nearest-neighbour search (faiss; the measured choice is in ``docs/evaluation.md``),
shrunk towards the training base rate so that it stays strictly inside (0, 1).
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from backchannel._io import atomic_savefig
from backchannel._standardize import standardize
from backchannel.errors import ParameterError, field_error_if

if TYPE_CHECKING:
    from backchannel.dataset import Dataset, ShardedRows

__all__ = [
    "BehaviorConfig",
    "BehaviorModel",
    "Calibration",
    "FoldBehavior",
    "behavior_for_fold",
    "calibration",
    "exact_neighbours",
    "fit_behavior",
    "plot_calibration",
    "recall_at_k",
    "smoothed_probability",
]

INDEXES = ("ivfpq", "flat")


@dataclass(frozen=True)
class BehaviorConfig:
    r"""How pi_b(laugh | s) is estimated: the neighbours, the index that finds them, the smoothing.

    With :math:`n_L(s)` laughs among the :math:`n(s)` neighbours found (:math:`n = k` unless the
    index finds fewer), the training base rate :math:`\hat p_0` and the prior strength :math:`\alpha`,

    .. math::

        \hat\pi_b(\mathrm{laugh} \mid s) = \frac{n_L(s) + \alpha \hat p_0}{n(s) + \alpha},
        \qquad \hat p_0 = \frac{L + 1}{N + 2},

    the posterior mean of a Beta prior of strength :math:`\alpha` centred on the base rate (``L`` laughs
    among ``N`` training states). The default index searches the standardised states in three stages
    (faiss): a PCA with a random rotation to ``pca_dims``, an inverted file of ``nlist`` k-means lists
    with 4-bit product-quantised codes (the SIMD "fast scan"), ``nprobe`` lists scanned per query; the
    best ``refine_factor * k`` candidates are then re-ranked by their exact distance in the full
    standardised space.

    References:
        Raghu et al., "Behaviour policy estimation in off-policy policy evaluation: calibration
        matters", 2018. Hyvönen et al., "Fast nearest neighbor search through sparse random
        projections and voting", 2016 (the search the paper used). Jégou et al., "Product
        quantization for nearest neighbor search", 2011.
    """

    k: int = 100
    """neighbours per query"""
    prior_strength: float = 10.0
    """alpha, pseudo-count of the Beta prior at the base rate; > 0 keeps pi_b inside (0, 1) (10: docs/evaluation.md)"""
    index: Literal["ivfpq", "flat"] = "ivfpq"
    """``ivfpq``: approximate (PCA, inverted file, fast-scan PQ, exact re-ranking); ``flat``: exact brute force"""
    pca_dims: int | None = 128
    """ivfpq: dimensions kept by the PCA before the coarse search (None or >= d: no PCA); re-ranking uses all"""
    nlist: int | None = None
    """ivfpq: k-means lists of the inverted file (None: 2^round(log2 sqrt N), at most N / 39)"""
    nprobe: int = 32
    """ivfpq: lists scanned per query (more: higher recall, slower)"""
    pq_m: int | None = None
    """ivfpq: 4-bit codes per state; must divide the searched dimensions (None: one per dimension)"""
    refine_factor: float = 2.0
    """ivfpq: candidates re-ranked exactly per query, as a multiple of k (>= 1)"""
    train_sample: int = 200_000
    """ivfpq: training states (drawn at random) that fit the PCA, the k-means lists and the codes"""
    threads: int = 0
    """threads for faiss (0: OMP_NUM_THREADS where set, as in a pool's worker; else every core this process may use)"""
    chunk: int = 65_536
    """states standardised and added or searched at a time (bounds the memory of a pass)"""
    seed: int = 0
    """seed of the training sample and of k-means"""
    progress: bool = True
    """show progress bars while adding and searching"""

    def __post_init__(self) -> None:
        field_error_if(self.k < 1, self, "k", "must be >= 1")
        if not (math.isfinite(self.prior_strength) and self.prior_strength > 0):
            raise ParameterError(
                f"BehaviorConfig.prior_strength={self.prior_strength!r} must be > 0 (0 would allow pi_b = 0 or 1)"
            )
        field_error_if(self.index not in INDEXES, self, "index", f"must be one of {'|'.join(INDEXES)}")
        for name in ("pca_dims", "nlist", "pq_m"):
            field_error_if(
                getattr(self, name) is not None and getattr(self, name) < 1, self, name, "must be >= 1 (or None)"
            )
        for name in ("nprobe", "train_sample", "chunk"):
            field_error_if(getattr(self, name) < 1, self, name, "must be >= 1")
        field_error_if(not self.refine_factor >= 1, self, "refine_factor", "must be >= 1")
        field_error_if(self.threads < 0, self, "threads", "must be >= 0 (0: all cores)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BehaviorConfig:
        return cls(**data)


def smoothed_probability(
    laughs: np.ndarray, found: np.ndarray, *, base_rate: float, prior_strength: float
) -> np.ndarray:
    """Shrink neighbour laugh fractions towards the base rate: (laughs + alpha p0) / (found + alpha).

    No value is 0 or 1 when ``0 < base_rate < 1`` and ``prior_strength > 0``: the numerator is at
    least ``alpha p0 > 0``, and since ``laughs <= found`` it falls short of the denominator by at
    least ``alpha (1 - p0) > 0``. (Where rounding would give 1.0, the largest float below 1 is
    returned.) A state with no neighbour found gets the base rate.

    Parameters
    ----------
    laughs : np.ndarray [shape=(n,)], int
        laughs among the neighbours of each state
    found : np.ndarray [shape=(n,)], int
        neighbours found for each state (``k`` unless the index found fewer)
    base_rate : float in (0, 1)
    prior_strength : float > 0

    Returns
    -------
    np.ndarray [shape=(n,)], float64 in (0, 1)

    Examples
    --------
    >>> smoothed_probability(np.array([0, 3, 10]), np.array([10, 10, 10]), base_rate=0.1, prior_strength=2.0)
    array([0.01666667, 0.26666667, 0.85      ])
    """
    if not 0 < base_rate < 1:
        raise ParameterError(f"base_rate={base_rate!r} must be in (0, 1)")
    if not prior_strength > 0:
        raise ParameterError(f"prior_strength={prior_strength!r} must be > 0")
    laughs = np.asarray(laughs, np.float64)
    found = np.asarray(found, np.float64)
    if np.any(laughs < 0) or np.any(laughs > found):
        raise ParameterError("laughs must be in [0, found] for every state")
    result = (laughs + prior_strength * base_rate) / (found + prior_strength)
    # exact arithmetic stays inside (0, 1); this only stops rounding from reaching 1.0 (tiny alpha, 1 - p0)
    clipped: np.ndarray = np.minimum(result, np.nextafter(1.0, 0.0))
    return clipped


@contextmanager
def _faiss_threads(threads: int) -> Iterator[Any]:
    import faiss

    before = faiss.omp_get_max_threads()
    # 0: OMP_NUM_THREADS where it is set (a pool's worker sets 1), else every core this process may use
    default = os.environ.get("OMP_NUM_THREADS", "")
    cores = int(default) if default.isdigit() and int(default) > 0 else len(os.sched_getaffinity(0))
    faiss.omp_set_num_threads(threads or cores)
    try:
        yield faiss
    finally:
        faiss.omp_set_num_threads(before)


def _check_normalization(mean: np.ndarray, std: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    mean = np.asarray(mean, np.float64)
    std = np.asarray(std, np.float64)
    if mean.shape != (dim,) or std.shape != (dim,):
        raise ParameterError(f"mean {mean.shape} and std {std.shape} must both be ({dim},), one per state dimension")
    bad = np.flatnonzero(~(np.isfinite(std) & (std > 0)) | ~np.isfinite(mean))
    if bad.size:
        raise ParameterError(
            f"std must be finite and > 0 and mean finite; dimension {bad[0]} has mean={float(mean[bad[0]])!r}, "
            f"std={float(std[bad[0]])!r} ({bad.size} such dimensions)"
        )
    return mean, std


class BehaviorModel:
    """pi_b(laugh | s) from the laughs of a state's nearest training states; built by :func:`fit_behavior`.

    Holds the index, the training actions and a reference (not a copy) to the training states, which
    :func:`recall_at_k` reads for exact search. Neighbour ids are positions in the training set, i.e.
    ``rows[id]`` of the array passed to :func:`fit_behavior` (``id`` itself when ``rows`` was None).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> x = rng.normal(size=(2000, 3)).astype(np.float32)
    >>> a = (x[:, 0] > 1).astype(np.uint8)
    >>> cfg = BehaviorConfig(k=20, prior_strength=1.0, index="flat", progress=False)
    >>> model = fit_behavior(x, a, mean=np.zeros(3), std=np.ones(3), config=cfg)
    >>> p = model.action_probabilities(np.array([[2.0, 0, 0], [-2.0, 0, 0]], np.float32))[:, 0]
    >>> bool(p[0] > 0.8 and p[1] < 0.02)
    True
    """

    def __init__(
        self,
        *,
        config: BehaviorConfig,
        index: Any,
        mean: np.ndarray,
        std: np.ndarray,
        actions: np.ndarray,
        states: np.ndarray | ShardedRows,
        rows: np.ndarray | None,
    ) -> None:
        self.config = config
        self.index = index
        self.mean = mean
        """(d,) float64, the standardisation's mean"""
        self.std = std
        """(d,) float64, the standardisation's standard deviation"""
        self.actions = actions
        """(N,) uint8, the training actions, by neighbour id"""
        self.states = states
        """the array the training states were read from (not copied)"""
        self.rows = rows
        """(N,) int64 rows of ``states`` that are the training set, or None for all of them"""
        laughs = int(np.count_nonzero(actions))
        self.base_rate = (laughs + 1) / (len(actions) + 2)
        """training laugh rate, Laplace-smoothed so that it lies in (0, 1) even without laughs"""

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def standardize(self, states: np.ndarray | ShardedRows) -> np.ndarray:
        """(n, d) float32 C-contiguous ``(states - mean) / std``."""
        return standardize(states, self.mean, self.std)

    def training_states(self, ids: np.ndarray) -> np.ndarray:
        """Raw training states (len(ids), d) of neighbour ids (sorted reads; works on memory maps)."""
        ids = np.asarray(ids, np.int64)
        rows = ids if self.rows is None else self.rows[ids]
        order = np.argsort(rows, kind="stable")
        out = np.empty((len(ids), self.dim), np.float32)
        out[order] = self.states[rows[order]]
        return out

    def neighbours(
        self, states: np.ndarray | ShardedRows, *, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest training states of each state, nearest first.

        Parameters
        ----------
        states : np.ndarray [shape=(M, d)]
            raw (unstandardised) states; may be a memory map, read ``config.chunk`` rows at a time
        rows : np.ndarray [shape=(n,)], int or None
            the rows of ``states`` to query (all when None)

        Returns
        -------
        ids : np.ndarray [shape=(n, k)], int64
            neighbour ids (positions in the training set); -1 where fewer than k were found
        distances : np.ndarray [shape=(n, k)], float32
            squared Euclidean distances in the standardised space
        """
        from tqdm import tqdm

        states, rows = self._check_states(states, rows)
        n = len(states) if rows is None else len(rows)
        k = self.config.k
        ids = np.empty((n, k), np.int64)
        distances = np.empty((n, k), np.float32)
        with (
            _faiss_threads(self.config.threads),
            tqdm(total=n, unit="state", unit_scale=True, desc="pi_b search", disable=not self.config.progress) as bar,
        ):
            start = 0
            for block in _chunks(states, rows, self.config.chunk):
                stop = start + len(block)
                distances[start:stop], ids[start:stop] = self.index.search(self.standardize(block), k)
                bar.update(len(block))
                start = stop
        return ids, distances

    def neighbour_counts(
        self, states: np.ndarray | ShardedRows, *, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Laughs among the neighbours and neighbours found, (n,) int64 each (arguments as :meth:`neighbours`)."""
        ids, _ = self.neighbours(states, rows=rows)
        valid = ids >= 0
        laughs = np.where(valid, self.actions[np.where(valid, ids, 0)], 0).sum(axis=1, dtype=np.int64)
        return laughs, valid.sum(axis=1, dtype=np.int64)

    def action_probabilities(
        self, states: np.ndarray | ShardedRows, *, rows: np.ndarray | None = None, kinds: int = 1
    ) -> np.ndarray:
        """(n, kinds) pi_b(kind k | s), strictly inside (0, 1): each kind's share of the neighbours, shrunk
        towards its training share (Laplace-smoothed over none and the kinds); see :class:`BehaviorConfig`.

        Arguments as :meth:`neighbours`.
        """
        ids, _ = self.neighbours(states, rows=rows)
        valid = ids >= 0
        codes = np.where(valid, self.actions[np.where(valid, ids, 0)], 0)
        found = valid.sum(axis=1, dtype=np.int64)
        out = np.empty((len(ids), kinds))
        for code in range(1, kinds + 1):
            base = (int(np.count_nonzero(self.actions == code)) + 1) / (len(self.actions) + kinds + 1)
            count = (codes == code).sum(axis=1, dtype=np.int64)
            out[:, code - 1] = smoothed_probability(
                count, found, base_rate=base, prior_strength=self.config.prior_strength
            )
        return out

    def _check_states(
        self, states: np.ndarray | ShardedRows, rows: np.ndarray | None = None
    ) -> tuple[np.ndarray | ShardedRows, np.ndarray | None]:
        if states.ndim != 2 or states.shape[1] != self.dim:
            raise ParameterError(f"states {states.shape} must be (n, {self.dim})")
        return states, _check_rows(rows, len(states))


def _check_rows(rows: np.ndarray | None, n: int) -> np.ndarray | None:
    if rows is None:
        return None
    rows = np.asarray(rows)
    if (
        rows.ndim != 1
        or not np.issubdtype(rows.dtype, np.integer)
        or (rows.size and (rows.min() < 0 or rows.max() >= n))
    ):
        raise ParameterError(f"rows must be a 1-D array of row numbers in [0, {n})")
    return rows.astype(np.int64, copy=False)


def _make_index(config: BehaviorConfig, dim: int, n: int, faiss: Any) -> tuple[Any, int]:
    """An empty faiss index for ``n`` states of ``dim``, and how many training states it needs (0: none)."""
    if config.index == "flat":
        return faiss.IndexFlatL2(dim), 0
    pca = config.pca_dims is not None and config.pca_dims < dim
    searched = config.pca_dims if pca and config.pca_dims is not None else dim
    pq_m = searched if config.pq_m is None else config.pq_m
    if searched % pq_m:
        raise ParameterError(f"BehaviorConfig.pq_m={pq_m} must divide the {searched} searched dimensions")
    nlist = max(1, min(1 << round(math.log2(math.sqrt(n))), n // 39)) if config.nlist is None else config.nlist
    sample = min(config.train_sample, n)
    if nlist > sample:
        raise ParameterError(
            f"BehaviorConfig.nlist={nlist} needs at least as many training states; there are {sample} "
            f"(train_sample={config.train_sample}, {n} states)"
        )
    transform = f"PCAR{searched}," if pca else ""
    base = faiss.index_factory(dim, f"{transform}IVF{nlist},PQ{pq_m}x4fs")
    ivf = faiss.extract_index_ivf(base)
    ivf.nprobe = config.nprobe
    ivf.cp.seed = config.seed
    index = faiss.IndexRefineFlat(base)
    index.k_factor = config.refine_factor
    return index, sample


def _chunks(states: np.ndarray | ShardedRows, rows: np.ndarray | None, chunk: int) -> Iterator[np.ndarray]:
    n = len(states) if rows is None else len(rows)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        yield states[start:stop] if rows is None else states[rows[start:stop]]


def fit_behavior(
    states: np.ndarray | ShardedRows,
    actions: np.ndarray,
    *,
    mean: np.ndarray,
    std: np.ndarray,
    config: BehaviorConfig = BehaviorConfig(),
    rows: np.ndarray | None = None,
) -> BehaviorModel:
    """Index the training states (standardised with ``mean`` and ``std``) for :class:`BehaviorModel`.

    The states are read ``config.chunk`` rows at a time, so ``states`` may be a memory map far larger
    than memory; the index keeps its own compact copy (for ``ivfpq``: 4-bit codes plus the
    standardised float32 states for exact re-ranking, about ``4 d + searched / 2`` bytes per state).

    Parameters
    ----------
    states : np.ndarray [shape=(M, d)], float
        raw states; the training set is ``states[rows]`` (all of them when ``rows`` is None)
    actions : np.ndarray [shape=(N,)], codes (0 none, 1 .. K the kinds; 0/1 for laughs)
        the action at each training state, aligned with ``rows`` (or with ``states``)
    mean, std : np.ndarray [shape=(d,)]
        the fold's training-split normalisation (``Dataset.normalization(fold)``); std > 0
    config : BehaviorConfig
    rows : np.ndarray [shape=(N,)], int or None
        rows of ``states`` that form the training set

    Returns
    -------
    BehaviorModel
    """
    if states.ndim != 2:
        raise ParameterError(f"states {states.shape} must be (n, d)")
    rows = _check_rows(rows, len(states))
    n = len(states) if rows is None else len(rows)
    actions = np.asarray(actions)
    if actions.shape != (n,):
        raise ParameterError(f"actions {actions.shape} must be ({n},), one per training state")
    if np.any((actions < 0) | (actions > 255) | (actions != np.round(actions))):
        raise ParameterError("actions must be action codes 0 (none), 1 (laugh) ... 255")
    if config.k > n:
        raise ParameterError(f"BehaviorConfig.k={config.k} exceeds the {n} training states")
    mean, std = _check_normalization(mean, std, states.shape[1])
    model = BehaviorModel(
        config=config, index=None, mean=mean, std=std, actions=actions.astype(np.uint8), states=states, rows=rows
    )
    from tqdm import tqdm

    with _faiss_threads(config.threads) as faiss:
        index, sample = _make_index(config, model.dim, n, faiss)
        if sample:
            picks = np.sort(np.random.default_rng(config.seed).choice(n, sample, replace=False))
            index.train(model.standardize(model.training_states(picks)))
        with tqdm(total=n, unit="state", unit_scale=True, desc="pi_b index", disable=not config.progress) as bar:
            for block in _chunks(states, rows, config.chunk):
                index.add(model.standardize(block))
                bar.update(len(block))
    model.index = index
    return model


def exact_neighbours(model: BehaviorModel, states: np.ndarray, *, chunk: int = 32_768) -> np.ndarray:
    """Exact k nearest training states (numpy brute force in the full standardised space), (n, k) int64.

    The reference :func:`recall_at_k` compares with; it reads every training state once per call,
    ``chunk`` at a time, so keep ``states`` to a sample (a few thousand).
    """
    k = model.config.k
    queries = model.standardize(model._check_states(states)[0])
    n = len(model)
    best_d = np.full((len(queries), k), np.inf, np.float32)
    best_i = np.full((len(queries), k), -1, np.int64)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        block = model.standardize(
            model.states[start:stop] if model.rows is None else model.states[model.rows[start:stop]]
        )
        # ||x - q||^2 = ||x||^2 - 2 x.q + ||q||^2; the last term is constant per query and left out
        d = np.einsum("ij,ij->i", block, block)[None, :] - 2 * (queries @ block.T)
        d = np.concatenate([best_d, d], axis=1)
        i = np.concatenate([best_i, np.broadcast_to(np.arange(start, stop), (len(queries), stop - start))], axis=1)
        keep = np.argpartition(d, k - 1, axis=1)[:, :k]
        best_d = np.take_along_axis(d, keep, axis=1)
        best_i = np.take_along_axis(i, keep, axis=1)
    order = np.argsort(best_d, axis=1, kind="stable")
    result: np.ndarray = np.take_along_axis(best_i, order, axis=1)
    return result


def recall_at_k(model: BehaviorModel, states: np.ndarray, *, sample: int = 2000, seed: int = 0) -> float:
    """Recall@k of the model's index against exact search, on ``sample`` of ``states`` drawn at random.

    The share of returned neighbours that are among the exact k nearest. Counted by distance, so
    that ties are not misses: a returned neighbour counts when its exact distance is at most that of
    the exact k-th neighbour (plus a relative 1e-5 for rounding); ids of -1 (not found) never count.

    Parameters
    ----------
    model : BehaviorModel
    states : np.ndarray [shape=(n, d)]
        raw query states (held-out ones, usually)
    sample : int > 0
        queries drawn without replacement (all when there are fewer)
    seed : int

    Returns
    -------
    float in [0, 1]
    """
    if sample < 1:
        raise ParameterError(f"sample={sample!r} must be >= 1")
    checked = model._check_states(states)[0]
    picks = np.sort(np.random.default_rng(seed).choice(len(checked), min(sample, len(checked)), replace=False))
    queries = np.asarray(checked[picks])
    exact = exact_neighbours(model, queries)
    approx, _ = model.neighbours(queries)
    z = model.standardize(queries).astype(np.float64)

    def distances(ids: np.ndarray) -> np.ndarray:
        x = model.standardize(model.training_states(np.maximum(ids, 0).ravel())).astype(np.float64)
        d = ((x.reshape(*ids.shape, -1) - z[:, None, :]) ** 2).sum(axis=2)
        return np.where(ids >= 0, d, np.inf)

    kth = distances(exact).max(axis=1, keepdims=True)
    hits = distances(approx) <= kth * (1 + 1e-5)
    return float(hits.mean())


@dataclass(frozen=True)
class Calibration:
    """A reliability curve and scores of predicted laugh probabilities against held-out actions."""

    edges: np.ndarray  # (B + 1,) bin edges of the predicted probability
    mean_predicted: np.ndarray  # (B,) mean prediction in each bin (nan when empty)
    observed: np.ndarray  # (B,) laugh frequency in each bin (nan when empty)
    counts: np.ndarray  # (B,) int64 states in each bin
    brier: float
    """mean squared error of the predictions"""
    base_rate: float
    """laugh frequency of the held-out actions"""
    base_rate_brier: float
    """Brier score of predicting ``base_rate`` everywhere (the best constant in hindsight)"""
    log_loss: float
    """mean negative log-likelihood (nats) of the actions under the predictions"""
    base_rate_log_loss: float
    """log loss of predicting ``base_rate`` everywhere"""
    states: int
    """predictions scored"""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values: arrays as lists, empty bins' nan as None."""

        def plain(a: np.ndarray) -> list[Any]:
            return [None if isinstance(v, float) and math.isnan(v) else v for v in a.tolist()]

        out: dict[str, Any] = dataclasses.asdict(self)
        for name in ("edges", "mean_predicted", "observed", "counts"):
            out[name] = plain(getattr(self, name))
        return out


def _log_loss(p: np.ndarray, y: np.ndarray) -> float:
    p = np.clip(p, 1e-300, 1 - 1e-16)
    return float(-np.mean(np.where(y == 1, np.log(p), np.log1p(-p))))


def calibration(
    p: np.ndarray, actions: np.ndarray, *, bins: int = 10, strategy: Literal["quantile", "uniform"] = "quantile"
) -> Calibration:
    """Reliability curve (binned mean prediction against observed frequency), Brier score and log loss.

    Laughs are rare (about 1.5 %), so most predictions are small: ``quantile`` bins (equal counts,
    merged where quantiles coincide, as they do for the k + 1 values a kNN estimate takes) show the
    curve where the data are; ``uniform`` bins split [0, 1] evenly.

    Parameters
    ----------
    p : np.ndarray [shape=(n,)], in [0, 1]
        predicted laugh probabilities
    actions : np.ndarray [shape=(n,)], 0/1
        what happened
    bins : int > 0
    strategy : "quantile" or "uniform"

    Returns
    -------
    Calibration

    Examples
    --------
    >>> cal = calibration(np.array([0.1, 0.1, 0.9, 0.9]), np.array([0, 0, 1, 1]), bins=2, strategy="uniform")
    >>> round(cal.brier, 4), round(cal.base_rate_brier, 4), cal.observed.tolist()
    (0.01, 0.25, [0.0, 1.0])
    """
    if bins < 1:
        raise ParameterError(f"bins={bins!r} must be >= 1")
    if strategy not in ("quantile", "uniform"):
        raise ParameterError(f"strategy={strategy!r} must be quantile|uniform")
    p = np.asarray(p, np.float64)
    y = np.asarray(actions).astype(np.float64)
    if p.ndim != 1 or p.shape != y.shape or p.size == 0:
        raise ParameterError(f"p {p.shape} and actions {y.shape} must be the same non-empty (n,)")
    if np.any(~np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ParameterError("p must be probabilities in [0, 1]")
    if np.any((y != 0) & (y != 1)):
        raise ParameterError("actions must be 0 or 1")
    if strategy == "uniform":
        edges = np.linspace(0.0, 1.0, bins + 1)
    else:
        edges = np.unique(np.quantile(p, np.linspace(0.0, 1.0, bins + 1)))
        if len(edges) == 1:
            edges = np.array([edges[0], edges[0]])
    which = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, len(edges) - 2)
    counts = np.bincount(which, minlength=len(edges) - 1).astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_predicted = np.bincount(which, weights=p, minlength=len(counts)) / counts
        observed = np.bincount(which, weights=y, minlength=len(counts)) / counts
    base = float(y.mean())
    return Calibration(
        edges=edges,
        mean_predicted=mean_predicted,
        observed=observed,
        counts=counts,
        brier=float(np.mean((p - y) ** 2)),
        base_rate=base,
        base_rate_brier=float(np.mean((base - y) ** 2)),
        log_loss=_log_loss(p, y),
        base_rate_log_loss=_log_loss(np.full_like(p, base), y),
        states=int(p.size),
    )


def plot_calibration(cal: Calibration, path: str | os.PathLike[str], *, title: str = "pi_b(laugh | s)") -> Path:
    """Reliability diagram (log axes, the diagonal, bins sized by count) and the bin counts, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    full = cal.counts > 0
    fig, (ax, hist) = plt.subplots(2, 1, figsize=(6, 7), height_ratios=(3, 1))
    positive = np.concatenate([cal.mean_predicted[full], cal.observed[full]])
    positive = positive[positive > 0]
    lo = max(float(positive.min()) if positive.size else 1e-3, 1e-6)
    ax.plot([lo, 1], [lo, 1], color="0.6", lw=1, ls="--", label="perfectly calibrated")
    sizes = 20 + 180 * cal.counts[full] / cal.counts.max()
    observed = np.maximum(cal.observed[full], lo / 2)  # an empty-of-laughs bin sits on the floor, not at -inf
    ax.plot(cal.mean_predicted[full], observed, color="#1e88e5", lw=1)
    ax.scatter(cal.mean_predicted[full], observed, s=sizes, color="#1e88e5", zorder=3, label="bins (area ~ count)")
    ax.axhline(cal.base_rate, color="#e53935", lw=0.8, label=f"base rate {cal.base_rate:.4f}")
    ax.set(xscale="log", yscale="log", xlabel="mean predicted pi_b(laugh | s)", ylabel="observed laugh frequency")
    ax.set_title(
        f"{title}: Brier {cal.brier:.5f} (base rate {cal.base_rate_brier:.5f}), "
        f"log loss {cal.log_loss:.4f} ({cal.base_rate_log_loss:.4f})",
        fontsize=8,
    )
    ax.legend(fontsize=7)
    hist.bar(np.arange(len(cal.counts)), cal.counts, color="0.5")
    hist.set(yscale="log", xlabel="bin", ylabel="states")
    fig.tight_layout()
    target = atomic_savefig(fig, path, dpi=100)
    plt.close(fig)
    return target


@dataclass(frozen=True)
class FoldBehavior:
    """pi_b of one fold: fitted on its training split, evaluated on its test split."""

    model: BehaviorModel
    rows: np.ndarray  # (M,) int64 dataset rows of the test split, trajectory by trajectory
    probability: np.ndarray  # (M,) float64 pi_b(laugh | s) at those rows, in (0, 1)
    calibration: Calibration
    """of ``probability`` against the test split's actions"""


def behavior_for_fold(dataset: Dataset, fold: int, config: BehaviorConfig = BehaviorConfig()) -> FoldBehavior:
    """Fit pi_b on fold ``fold``'s training split (its normalisation) and evaluate it on its test split."""
    train, test = dataset.rows(dataset.split(fold, "train")), dataset.rows(dataset.split(fold, "test"))
    if not len(test):
        raise ParameterError(f"fold {fold} has no test trajectories")
    mean, std = dataset.normalization(fold)
    model = fit_behavior(
        dataset.states, np.asarray(dataset.actions[train]), mean=mean, std=std, config=config, rows=train
    )
    probability = model.action_probabilities(dataset.states, rows=test)[:, 0]
    return FoldBehavior(
        model=model,
        rows=test,
        probability=probability,
        calibration=calibration(probability, np.asarray(dataset.actions[test])),
    )
