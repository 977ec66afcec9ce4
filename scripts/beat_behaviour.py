"""Learners that learn from the reward alone and beat the recorded behaviour when deployed (issue 30).

Every learner here sees only what a recording holds: the user's states, the agent's logged laughs and
the connection events (the reward). None reads the hidden opportunity labels, except the *ceiling*
rows, which are privileged references (a classifier of the user's open opportunities trained on the
hidden labels, from the state alone and from the states of the last 5 s).

Per fold: the training split's ready rows (the bout gate over the logged laughs: not laughing, the gap
passed), every logged onset and every ``--stride``-th other ready row. A decision at row i sees the
state of row i - 1 (what the streaming extractor gives the deployed policy at that step), and, with
memory, the states 1, 2, 3 and 4 s before it. The outcome of row i is the number of the user's
connection events in the ``--lookahead`` seconds from it (``events.npy``, as the reward counts them).

Learners (``--learners``; ``-now`` = the state alone, ``-mem`` = with the states 1-4 s back):

- ``ceiling``: logistic regression of the hidden opportunity label (privileged; acts at P > 0.5);
- ``uplift``: ridge of the residual outcome after an onset on a baseline V(h) fitted to non-onset
  ready rows (the one-step advantage of starting a laugh, Monte Carlo; ridge penalty by grouped CV);
- ``bc``: logistic regression of the behaviour's onsets (behaviour cloning, no reward);
- ``onestep``: the advantage-weighted behaviour policy pi ~ pi_b exp(A / beta) with the two models
  above: score = logit pi_b(h) + A(h) / beta (Brandfonbrener et al. 2021);
- ``awr``: an MLP onset classifier weighted per row by exp(A_i / beta), A_i = outcome - V(h_i)
  (AWR / AWAC's policy extraction on Monte Carlo advantages);
- ``iql``: the same with V fitted as the tau-expectile of the outcome over both actions (IQL's value).

Each learned policy starts a laugh (through the bout gate, lambda = 0.1 per ready step) where its score
is in the top ``--share`` of the training ready rows, and not within ``--refractory`` s of its own
last onset. Deployed over new dialogs of the fold's test persons (``--world test``, as ``evaluate``'s
deployed truth) or of new persons of another seed (``--world other``), paired with the recorded
behaviour, the oracle and never in the same call; prints one table row per policy and writes JSON.

    python scripts/beat_behaviour.py --dataset /work/research-data/dataset --fold 0 \\
        --learners ceiling-now,ceiling-mem,uplift-mem,onestep-mem --dialogs 20 --out results.json
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from backchannel.actions import ActionModel, gate_trace
from backchannel.dataset import Dataset
from backchannel.evaluate._targets import ReferencePolicy
from backchannel.evaluate._truth import opportunity_open, simulated_origin, true_deployed_values
from backchannel.sim import Estimate, deployed_values_many

LAG_STEPS = (0, 40, 80, 120, 160)  # the state now and 1, 2, 3, 4 s earlier (40 steps a second)
Scorer = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class FoldData:
    """The training rows of one fold: features (lags x 209, raw), onset, hidden label, outcome, trajectory."""

    x: np.ndarray  # (N, 5 * 209) float32
    onset: np.ndarray  # (N,) bool
    opportunity: np.ndarray  # (N,) bool: hidden label, for the ceiling and the diagnostics only
    outcome: np.ndarray  # (N,) float64: user's connection events in the look-ahead
    group: np.ndarray  # (N,) int: trajectory (grouped cross-validation)
    model: ActionModel
    minutes: float  # minutes of the split
    onsets: int  # logged onsets in the split


def fold_data(ds: Dataset, fold: int, part: str, *, stride: int, lookahead_s: float, seed: int) -> FoldData:
    """The rows of ``fold``'s ``part`` split (see the module docstring)."""
    trajectories = ds.split(fold, part)
    lengths = np.array([t.length for t in trajectories])
    rows = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in trajectories])
    model = ActionModel.fit(np.asarray(ds.actions[rows]), lengths, step_s=trajectories[0].step_s)
    origin = simulated_origin(ds)
    horizon = int(round(lookahead_s / trajectories[0].step_s))
    rng = np.random.default_rng(seed)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "onset", "opportunity", "outcome", "group")}
    n_onsets = 0
    for k, t in enumerate(tqdm(trajectories, desc=f"fold {fold} {part} rows", unit="trajectory")):
        a = np.asarray(ds.actions[t.rows])
        _, elapsed, silent = gate_trace(a, np.array([t.length]))
        ready = (elapsed == 0) & (silent >= model.gaps[0])
        onset = ready & (a > 0)
        n_onsets += int(onset.sum())
        cum = np.concatenate([[0], np.cumsum(ds.connection_events(np.arange(t.offset, t.offset + t.length)))])
        i = np.arange(t.length)
        usable = ready & (i >= 1) & (i + horizon <= t.length)
        pick = usable & (onset | ((i + rng.integers(stride)) % stride == 0))
        idx = np.flatnonzero(pick)
        states = np.asarray(ds.states[t.rows], np.float32)
        parts["x"].append(np.concatenate([states[np.maximum(idx - 1 - lag, 0)] for lag in LAG_STEPS], axis=1))
        parts["onset"].append(onset[idx])
        parts["opportunity"].append(opportunity_open([t], origin)[idx])
        parts["outcome"].append((cum[idx + horizon] - cum[idx]).astype(np.float64))
        parts["group"].append(np.full(len(idx), k))
    joined = {k: np.concatenate(v) for k, v in parts.items()}
    minutes = float(lengths.sum() * trajectories[0].step_s / 60)
    return FoldData(model=model, minutes=minutes, onsets=n_onsets, **joined)


def cached_fold(ds: Dataset, fold: int, part: str, *, stride: int, lookahead_s: float, cache: Path) -> FoldData:
    """:func:`fold_data`, kept in ``cache`` (the features of a fold take a minute to gather)."""
    path = cache / f"fold{fold}-{part}-stride{stride}-look{lookahead_s:g}.npz"
    model_path = path.with_suffix(".model.json")
    if path.is_file() and model_path.is_file():
        with np.load(path) as z:
            meta = json.loads(model_path.read_text())
            arrays = {k: z[k] for k in ("x", "onset", "opportunity", "outcome", "group")}
        return FoldData(
            model=ActionModel.from_dict(meta["model"]), minutes=meta["minutes"], onsets=meta["onsets"], **arrays
        )
    data = fold_data(ds, fold, part, stride=stride, lookahead_s=lookahead_s, seed=fold)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, x=data.x, onset=data.onset, opportunity=data.opportunity, outcome=data.outcome, group=data.group)
    model_path.write_text(json.dumps({"model": data.model.to_dict(), "minutes": data.minutes, "onsets": data.onsets}))
    return data


def columns(memory: bool) -> slice:
    """The feature columns of the state alone or of all five lags."""
    return slice(0, None) if memory else slice(0, 209)


class Standard:
    """Standardisation by the training rows' mean and sd (what a saved model would carry)."""

    def __init__(self, x: np.ndarray) -> None:
        self.mean = x.mean(axis=0, dtype=np.float64).astype(np.float32)
        self.std = np.maximum(x.std(axis=0, dtype=np.float64), 1e-6).astype(np.float32)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.asarray((x - self.mean) / self.std, np.float32)


def gram(z: np.ndarray, chunk: int = 20_000) -> np.ndarray:
    """Z^T Z in float64, in chunks (Z float32 with a column of ones appended by the caller)."""
    out = np.zeros((z.shape[1], z.shape[1]))
    for a in range(0, len(z), chunk):
        b = z[a : a + chunk].astype(np.float64)
        out += b.T @ b
    return out


def with_one(z: np.ndarray) -> np.ndarray:
    return np.concatenate([z, np.ones((len(z), 1), np.float32)], axis=1)


def ridge(z: np.ndarray, y: np.ndarray, lam: float, weights: np.ndarray | None = None) -> np.ndarray:
    """Ridge coefficients (with intercept, not penalised) of y on standardised z."""
    zz = with_one(z)
    w = np.ones(len(zz)) if weights is None else weights
    g = gram(zz * np.sqrt(w)[:, None].astype(np.float32))
    penalty = lam * np.eye(len(g))
    penalty[-1, -1] = 0.0
    return np.asarray(np.linalg.solve(g + penalty, zz.T.astype(np.float64) @ (w * y)))


def linear(coef: np.ndarray) -> Scorer:
    return lambda z: np.asarray(z @ coef[:-1].astype(np.float32) + coef[-1], np.float64)


def grouped_cv_ridge(z: np.ndarray, y: np.ndarray, group: np.ndarray, lams: tuple[float, ...]) -> float:
    """The ridge penalty of least held-out squared error over 5 folds of whole trajectories (the toolkit's)."""
    from backchannel.learn._onestep import grouped_lambda

    return grouped_lambda(z, y, group, lams)


def logistic(z: np.ndarray, y: np.ndarray, *, c: float = 0.05, weights: np.ndarray | None = None) -> Scorer:
    """L2 logistic regression's logit (scikit-learn, lbfgs)."""
    from sklearn.linear_model import LogisticRegression

    fit = LogisticRegression(C=c, max_iter=300).fit(z, y, sample_weight=weights)
    return linear(np.r_[fit.coef_[0], fit.intercept_[0]])


def expectile(z: np.ndarray, y: np.ndarray, tau: float, lam: float, iterations: int = 8) -> np.ndarray:
    """Linear tau-expectile regression by iteratively reweighted ridge (IQL's value on Monte Carlo returns)."""
    coef = ridge(z, y, lam)
    for _ in range(iterations):
        w = np.where(y > linear(coef)(z), tau, 1 - tau)
        coef = ridge(z, y, lam, weights=w)
    return coef


def mlp_classifier(z: np.ndarray, y: np.ndarray, weights: np.ndarray, *, epochs: int, seed: int) -> Scorer:
    """A weighted MLP onset classifier (D -> 64 -> 1, ReLU, Adam, weight decay); returns its logit in numpy."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(z.shape[1], 64), torch.nn.ReLU(), torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
    zt, yt, wt = (
        torch.from_numpy(z),
        torch.from_numpy(y.astype(np.float32)),
        torch.from_numpy(weights.astype(np.float32)),
    )
    wt = wt / wt.mean()
    rng = np.random.default_rng(seed)
    for _ in range(epochs):
        for batch in np.array_split(rng.permutation(len(z)), max(1, len(z) // 1024)):
            b = torch.from_numpy(batch)
            logit = net(zt[b])[:, 0]
            loss = (wt[b] * torch.nn.functional.binary_cross_entropy_with_logits(logit, yt[b], reduction="none")).mean()
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
    w1, b1 = net[0].weight.detach().numpy().T.copy(), net[0].bias.detach().numpy().copy()
    w2, b2 = net[2].weight.detach().numpy()[0].copy(), float(net[2].bias.detach().numpy()[0])
    return lambda x: np.asarray(np.maximum(x @ w1 + b1, 0) @ w2 + b2, np.float64)


@dataclass(frozen=True)
class Learned:
    """A learned score on standardised features of the state alone or with memory, and what it acts at."""

    name: str
    memory: bool
    score: Scorer
    threshold: float
    standard: Standard
    notes: dict[str, float]


_BASELINES: dict[tuple[bool, float | None], np.ndarray] = {}


def advantages(z: np.ndarray, d: FoldData, *, memory: bool, tau: float | None) -> tuple[np.ndarray, dict[str, float]]:
    """A_i = outcome_i - V(h_i), V by ridge on the non-onset rows (tau None) or the tau-expectile over all rows
    (fitted once per feature set and kept: the Gram matrix of the rows is the costly part)."""
    key = (memory, tau)
    if key not in _BASELINES:
        lam = 1e3
        if tau is None:
            _BASELINES[key] = ridge(z[~d.onset], d.outcome[~d.onset], lam)
        else:
            _BASELINES[key] = expectile(z, d.outcome, tau, lam, iterations=3)
    adv = d.outcome - linear(_BASELINES[key])(z)
    return adv, {"mean_A_onset": float(adv[d.onset].mean()), "sd_A_onset": float(adv[d.onset].std())}


def fit_learner(name: str, d: FoldData, *, share: float, beta: float, epochs: int, seed: int) -> Learned:
    """Fit one learner (``family-now`` or ``family-mem``) on the fold's training rows."""
    family, _, view = name.partition("-")
    memory = view == "mem"
    standard = Standard(d.x[:, columns(memory)])
    z = standard(d.x[:, columns(memory)])
    notes: dict[str, float] = {}
    if family == "ceiling":
        score = logistic(z, d.opportunity)
        return Learned(name, memory, score, 0.0, standard, notes)  # P > 0.5: logit > 0
    if family in ("uplift", "onestep"):
        adv, notes = advantages(z, d, memory=memory, tau=None)
        lam = grouped_cv_ridge(z[d.onset], adv[d.onset], d.group[d.onset], (1e2, 1e3, 1e4, 1e5))
        uplift = linear(ridge(z[d.onset], adv[d.onset], lam))
        notes["ridge_lambda"] = lam
        if family == "uplift":
            score = uplift
        else:
            bc = logistic(z, d.onset)
            spread = float(np.std(uplift(z[~d.onset])))
            notes["sd_uplift"] = spread
            score = lambda x, bc=bc, up=uplift, s=spread: bc(x) + up(x) / (beta * s)  # noqa: E731
    elif family == "bc":
        score = logistic(z, d.onset)
    elif family in ("awr", "iql"):
        adv, notes = advantages(z, d, memory=memory, tau=None if family == "awr" else 0.8)
        scale = float(adv[d.onset].std())
        weights = np.exp(np.clip(adv / (beta * scale), -5.0, 3.0)) if beta > 0 else np.ones(len(adv))
        score = mlp_classifier(z, d.onset, weights, epochs=epochs, seed=seed)
    else:
        raise SystemExit(f"--learners: unknown learner {name!r}")
    pool = score(z[~d.onset])  # the uniform sample of ready rows
    threshold = float(np.quantile(pool, 1 - share))
    return Learned(name, memory, score, threshold, standard, notes)


class HistoryPolicy:
    """A learned score acting in the simulator through the bout gate, with the states of the last 4 s kept.

    It starts a laugh (lambda per ready step) where score >= threshold, not within ``refractory`` steps of
    its own last onset. A deployed decision sees the state of the step before, as in training.
    """

    needs_observation = True

    def __init__(self, learned: Learned, model: ActionModel, refractory: int) -> None:
        self.learned, self.model, self.refractory = learned, model, refractory
        self.depth = LAG_STEPS[-1] + 1

    def reset(self, n: int) -> None:
        self.ring = np.zeros((n, self.depth, 209), np.float32)
        self.count = np.zeros(n, np.int64)
        self.at = 0
        self.since = np.full(n, 1 << 30, np.int64)
        self.was_laughing = np.zeros(n, bool)

    def __call__(self, view: object) -> np.ndarray:
        rows = np.arange(len(self.count))
        obs = np.asarray(view.observation, np.float32)  # type: ignore[attr-defined]
        valid = obs.any(axis=1)
        self.at = (self.at + 1) % self.depth
        self.ring[valid, self.at] = obs[valid]
        self.count += valid
        laughing = np.asarray(view.agent_laughing, bool)  # type: ignore[attr-defined]
        self.since = np.where(laughing & ~self.was_laughing, 0, self.since + 1)
        self.was_laughing = laughing
        lags = LAG_STEPS if self.learned.memory else LAG_STEPS[:1]
        back = [np.minimum(lag, np.maximum(self.count - 1, 0)) for lag in lags]
        x = np.concatenate([self.ring[rows, (self.at - b) % self.depth] for b in back], axis=1)
        choose = (self.learned.score(self.learned.standard(x)) >= self.learned.threshold) & (self.count > 0)
        choose &= self.since >= self.refractory
        return self.model.target_onset(choose)


class Counted:
    """A gated policy that counts its onsets and those inside one of the user's opportunities."""

    def __init__(self, policy: ReferencePolicy) -> None:
        self.policy = policy
        self.needs_observation = policy.needs_observation

    def reset(self, n: int) -> None:
        self.policy.reset(n)
        self.was_laughing = np.zeros(n, bool)
        self.onsets = np.zeros(n, np.int64)
        self.hits = np.zeros(n, np.int64)

    def __call__(self, view: object) -> np.ndarray:
        laughing = np.asarray(view.agent_laughing, bool)  # type: ignore[attr-defined]
        started = laughing & ~self.was_laughing
        self.was_laughing = laughing
        rows = np.arange(len(laughing))
        self.onsets += started
        self.hits += started & view.hidden.opportunity[rows, view.user]  # type: ignore[attr-defined]
        return self.policy(view)[:, 1]  # P(laugh): the gated policy gives (N, 2) over none and laugh


def auc(positive: np.ndarray, score: np.ndarray) -> float:
    """ROC AUC by the rank-sum identity, ties counted half."""
    from scipy.stats import rankdata

    ranks = rankdata(score)
    n_pos = int(positive.sum())
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * (len(positive) - n_pos)))


def deploy(
    policies: list[object], ds: Dataset, fold: int, *, dialogs: int, world: str, seed: int, minutes: float | None
) -> tuple[np.ndarray, float]:
    """(1 + policies, dialogs) deployed values, row 0 the recorded behaviour, all paired in one world; and
    the dialogs' minutes. ``minutes`` shortens the dialogs (screening); persons and seeds are the same."""
    import dataclasses

    origin = simulated_origin(ds)
    if minutes is not None:
        origin = dataclasses.replace(origin, config=dataclasses.replace(origin.config, minutes=minutes))
    everything = [None, *policies]
    if world == "test":
        values = true_deployed_values(
            lambda: everything,  # type: ignore[arg-type, return-value]
            ds.split(fold, "test"),
            origin,
            dialogs=dialogs // 2,
            progress=True,
        )
        return values, origin.config.minutes
    half = dialogs // 2
    values = deployed_values_many(
        everything,
        config=origin.config,
        dialogs=dialogs,
        seed=origin.seed + 1000 + seed,
        agent=[0] * half + [1] * half,
        progress=True,
    )
    return values, origin.config.minutes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--fold", type=int, default=0)
    parser.add_argument("--learners", default="ceiling-now,ceiling-mem,uplift-mem,onestep-mem")
    parser.add_argument("--dialogs", type=int, default=20, help="deployed dialogs in all (even; half per role)")
    parser.add_argument("--minutes", type=float, default=None, help="shorter deployed dialogs (screening)")
    parser.add_argument("--world", choices=("test", "other"), default="test")
    parser.add_argument("--share", type=float, default=0.04, help="share of training ready rows a policy chooses")
    parser.add_argument("--beta", type=float, default=1.0, help="temperature, in sd of the onsets' advantage")
    parser.add_argument("--refractory", type=float, default=5.0, help="seconds after its own onset")
    parser.add_argument("--ceiling-refractory", type=float, default=5.0, help="the same for the ceiling rows")
    parser.add_argument("--stride", type=int, default=16)
    parser.add_argument("--lookahead", type=float, default=30.0)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", type=Path, default=Path("/work/research-data/cache"))
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    started = time.perf_counter()
    ds = Dataset(args.dataset)
    train = cached_fold(ds, args.fold, "train", stride=args.stride, lookahead_s=args.lookahead, cache=args.cache)
    test = cached_fold(ds, args.fold, "test", stride=args.stride, lookahead_s=args.lookahead, cache=args.cache)
    print(
        f"fold {args.fold}: {len(train.x):,} training rows ({int(train.onset.sum())} onsets of {train.onsets} "
        f"in {train.minutes:.0f} min), {time.perf_counter() - started:.0f} s",
        flush=True,
    )
    learned = []
    for name in args.learners.split(","):
        fit = fit_learner(name, train, share=args.share, beta=args.beta, epochs=args.epochs, seed=args.seed)
        z = fit.standard(test.x[:, columns(fit.memory)])
        s = fit.score(z)
        fit.notes["auc_test"] = auc(test.opportunity, s)
        fit.notes["chosen_in_opportunity_test"] = float(test.opportunity[s >= fit.threshold].mean())
        learned.append(fit)
        print(f"  {name}: held-out AUC {fit.notes['auc_test']:.3f}, {time.perf_counter() - started:.0f} s", flush=True)
    refractory = int(round(args.refractory / 0.025))
    model = train.model
    counted = [
        Counted(ReferencePolicy(model, "oracle")),
        Counted(ReferencePolicy(model, "never")),
    ]
    names = ["oracle", "never"]
    for fit in learned:
        refr = int(round(args.ceiling_refractory / 0.025)) if fit.name.startswith("ceiling") else refractory
        counted.append(Counted(HistoryPolicy(fit, model, refr)))  # type: ignore[arg-type]
        names.append(fit.name)
    values, minutes = deploy(
        counted, ds, args.fold, dialogs=args.dialogs, world=args.world, seed=args.seed, minutes=args.minutes
    )
    report(args, names, counted, learned, values, minutes, train)
    print(f"done in {time.perf_counter() - started:.0f} s", flush=True)


def report(args, names, counted, learned, values, minutes, train) -> None:  # type: ignore[no-untyped-def]
    """Print the table and write the JSON."""
    behaviour = Estimate.of(values[0])
    gains = {n: Estimate.of(values[i + 1] - values[0]) for i, n in enumerate(names)}
    oracle = gains["oracle"].mean
    ceiling = gains["ceiling-mem"].mean if "ceiling-mem" in gains else float("nan")
    print(f"fold {args.fold}, world {args.world}, {values.shape[1]} dialogs; behaviour {behaviour}")
    print("| policy | value | gain [95 % CI] | of oracle | of memory ceiling | laughs/min | onsets in opp. | AUC |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    notes = {f.name: f.notes for f in learned}
    for i, n in enumerate(names):
        c = counted[i]
        per_min = float(c.onsets.sum() / (len(c.onsets) * minutes))
        in_opp = float(c.hits.sum() / max(1, c.onsets.sum()))
        g = gains[n]
        a = notes.get(n, {}).get("auc_test", float("nan"))
        print(
            f"| {n} | {values[i + 1].mean():.2f} | {g.mean:+.2f} [{g.low:+.2f}, {g.high:+.2f}] | {g.mean / oracle:.0%} "
            f"| {g.mean / ceiling:.0%} | {per_min:.2f} | {in_opp:.0%} | {a:.3f} |"
        )
        rows.append(
            {
                "policy": n,
                "value": float(values[i + 1].mean()),
                "gain": g.mean,
                "gain_low": g.low,
                "gain_high": g.high,
                "laughs_per_min": per_min,
                "onsets_in_opportunity": in_opp,
                "notes": notes.get(n, {}),
            }
        )
    if args.out:
        record = {
            "args": {k: str(v) for k, v in vars(args).items()},
            "behaviour_value": behaviour.mean,
            "behaviour_low": behaviour.low,
            "behaviour_high": behaviour.high,
            "behaviour_onsets_per_min_train": train.onsets / train.minutes,
            "rows": rows,
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
