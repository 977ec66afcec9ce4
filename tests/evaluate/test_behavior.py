"""The behavior policy by nearest neighbours: recovery of a known logging policy, bounds, recall, calibration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backchannel.dataset import ArrayTrajectory, dataset_from_arrays
from backchannel.errors import ParameterError
from backchannel.evaluate import (
    BehaviorConfig,
    behavior_for_fold,
    calibration,
    exact_neighbours,
    fit_behavior,
    plot_calibration,
    recall_at_k,
    smoothed_probability,
)


def logging_world(rng: np.random.Generator, n: int, dim: int = 30) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States of a 4-cluster mixture on a 5-dim latent space, seen through a fixed linear map with very
    different scales and offsets per dimension; laughs ~ Bernoulli(p(z)) with p a smooth logistic."""
    world = np.random.default_rng(7)  # the same world for every call; only the draws differ
    centres = world.normal(0, 2.5, (4, 5))
    mixing = world.normal(size=(5, dim))
    scales = 10 ** world.uniform(-2, 2, dim)
    offsets = world.normal(0, 50, dim)
    z = centres[rng.integers(0, 4, n)] + rng.normal(size=(n, 5))
    x = (z @ mixing + 0.05 * rng.normal(size=(n, dim))) * scales + offsets
    p = 1 / (1 + np.exp(-(1.6 * z[:, 0] - 1.2 * z[:, 1] - 3.0)))
    return x.astype(np.float32), (rng.random(n) < p).astype(np.uint8), p


@pytest.fixture(scope="module")
def world() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(20190903)
    x, a, _ = logging_world(rng, 40_000)
    q, b, p = logging_world(rng, 3_000)
    return {
        "x": x,
        "a": a,
        "q": q,
        "b": b,
        "p": p,
        "mean": x.mean(0, dtype=np.float64),
        "std": x.std(0, dtype=np.float64),
    }


@pytest.mark.parametrize("index", ["flat", "ivfpq"])
def test_knn_recovers_a_known_logging_policy(world, index):
    # i.i.d. logging: the default alpha is sized for runs of near-identical neighbours, a small one fits here
    config = BehaviorConfig(k=100, prior_strength=1.0, index=index, pca_dims=16, progress=False)
    model = fit_behavior(world["x"], world["a"], mean=world["mean"], std=world["std"], config=config)
    estimate = model.action_probabilities(world["q"])[:, 0]
    error = np.abs(estimate - world["p"]).mean()
    base_error = np.abs(world["a"].mean() - world["p"]).mean()
    assert error < 0.04, error
    assert error < 0.3 * base_error, (error, base_error)
    assert np.corrcoef(estimate, world["p"])[0, 1] > 0.95


def test_probabilities_are_never_0_or_1(rng):
    x = rng.normal(size=(5000, 3)).astype(np.float32)
    certain = (x[:, 0] > 0).astype(np.uint8)  # every neighbour far from the boundary agrees
    cfg = BehaviorConfig(k=10, index="flat", progress=False)
    for actions in (certain, np.zeros(5000, np.uint8), np.ones(5000, np.uint8)):
        model = fit_behavior(x, actions, mean=np.zeros(3), std=np.ones(3), config=cfg)
        p = model.action_probabilities(np.array([[4.0, 0, 0], [-4.0, 0, 0], [0.0, 0, 0]], np.float32))[:, 0]
        assert p.dtype == np.float64
        assert np.all((p > 0) & (p < 1)), p
        assert 0 < model.base_rate < 1
    lows = smoothed_probability(np.zeros(3), np.full(3, 10), base_rate=1e-9, prior_strength=1e-6)
    highs = smoothed_probability(np.full(3, 10), np.full(3, 10), base_rate=1 - 1e-9, prior_strength=1e-6)
    assert np.all(lows > 0) and np.all(highs < 1)


def test_smoothing_is_the_beta_posterior_mean():
    p = smoothed_probability(np.array([0, 5, 10]), np.array([10, 10, 10]), base_rate=0.2, prior_strength=5.0)
    np.testing.assert_allclose(p, [(0 + 1) / 15, (5 + 1) / 15, (10 + 1) / 15])


def test_exact_neighbours_match_numpy_brute_force(world):
    x, q = world["x"][:3000], world["q"][:40]
    model = fit_behavior(
        x,
        world["a"][:3000],
        mean=world["mean"],
        std=world["std"],
        config=BehaviorConfig(k=15, index="flat", progress=False),
    )
    z, zq = model.standardize(x).astype(np.float64), model.standardize(q).astype(np.float64)
    full = ((zq[:, None, :] - z[None, :, :]) ** 2).sum(axis=2)
    np.testing.assert_array_equal(exact_neighbours(model, q, chunk=700), np.argsort(full, axis=1)[:, :15])
    np.testing.assert_array_equal(model.neighbours(q)[0], np.argsort(full, axis=1)[:, :15])
    assert recall_at_k(model, q) == 1.0


def test_ann_recall_at_k_against_exact_search(world):
    config = BehaviorConfig(k=50, pca_dims=16, progress=False)
    model = fit_behavior(world["x"], world["a"], mean=world["mean"], std=world["std"], config=config)
    assert recall_at_k(model, world["q"], sample=300, seed=1) >= 0.95
    # the coarsest search misses more, and the measure says so
    coarse = fit_behavior(
        world["x"],
        world["a"],
        mean=world["mean"],
        std=world["std"],
        config=BehaviorConfig(k=50, pca_dims=4, nprobe=1, refine_factor=1, progress=False),
    )
    assert recall_at_k(coarse, world["q"], sample=300, seed=1) < 0.9


def test_memory_map_and_rows_give_the_training_subset(world, tmp_path):
    path = tmp_path / "states.npy"
    np.save(path, world["x"][:6000])
    mm = np.load(path, mmap_mode="r")
    rows = np.arange(1000, 6000)
    cfg = BehaviorConfig(k=20, index="flat", chunk=777, progress=False)
    a = world["a"][:6000]
    via_rows = fit_behavior(mm, a[rows], mean=world["mean"], std=world["std"], config=cfg, rows=rows)
    copied = fit_behavior(world["x"][1000:6000], a[1000:], mean=world["mean"], std=world["std"], config=cfg)
    np.testing.assert_allclose(
        via_rows.action_probabilities(world["q"])[:, 0], copied.action_probabilities(world["q"])[:, 0]
    )
    np.testing.assert_allclose(
        via_rows.action_probabilities(mm, rows=np.arange(50))[:, 0], copied.action_probabilities(world["x"][:50])[:, 0]
    )


def test_calibration_of_a_perfectly_calibrated_predictor(rng):
    p = rng.uniform(0, 1, 400_000)
    y = (rng.random(p.size) < p).astype(np.uint8)
    cal = calibration(p, y, bins=10, strategy="uniform")
    np.testing.assert_allclose(cal.edges, np.linspace(0, 1, 11))
    np.testing.assert_allclose(cal.observed, cal.mean_predicted, atol=0.01)
    assert cal.counts.sum() == p.size
    # E[(p - y)^2] = E[p (1 - p)] = 1/6 for p ~ U(0, 1); the best constant (y's mean) scores y's variance
    assert cal.brier == pytest.approx(1 / 6, abs=2e-3)
    assert cal.base_rate_brier == pytest.approx(y.mean() * (1 - y.mean()))
    assert cal.brier < cal.base_rate_brier


def test_calibration_by_hand():
    p = np.array([0.1, 0.2, 0.2, 0.6, 0.9])
    y = np.array([0, 0, 1, 1, 1])
    cal = calibration(p, y, bins=2, strategy="uniform")
    assert cal.brier == pytest.approx((0.01 + 0.04 + 0.64 + 0.16 + 0.01) / 5)
    assert cal.base_rate == pytest.approx(0.6)
    assert cal.base_rate_brier == pytest.approx((2 * 0.36 + 3 * 0.16) / 5)
    assert cal.counts.tolist() == [3, 2]
    np.testing.assert_allclose(cal.mean_predicted, [0.5 / 3, 0.75])
    np.testing.assert_allclose(cal.observed, [1 / 3, 1.0])
    expected = -(np.log(0.9) + np.log(0.8) + np.log(0.2) + np.log(0.6) + np.log(0.9)) / 5
    assert cal.log_loss == pytest.approx(expected)
    json.dumps(cal.to_dict())


def test_quantile_bins_merge_repeated_values():
    p = np.r_[np.full(90, 0.01), np.linspace(0.2, 0.8, 10)]
    cal = calibration(p, (p > 0.5).astype(np.uint8), bins=10)
    assert cal.counts.sum() == 100 and np.all(cal.counts > 0)
    assert len(cal.edges) == len(cal.counts) + 1 < 11


def test_plot_calibration_writes_a_png(tmp_path, rng):
    p = rng.uniform(0.001, 0.1, 5000)
    cal = calibration(p, (rng.random(5000) < p).astype(np.uint8))
    out = plot_calibration(cal, tmp_path / "calibration.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [f.name for f in tmp_path.iterdir()] == ["calibration.png"]


def test_behavior_for_fold_scores_the_test_split(tmp_path, rng):
    trajectories = []
    for session in ("s1", "s2", "s3"):
        x, a, _ = logging_world(rng, 4000)
        trajectories.append(ArrayTrajectory(x, a, np.zeros(4000, np.float32), session=session))
    from backchannel.dataset import Dataset

    ds = Dataset(dataset_from_arrays(tmp_path / "ds", trajectories))
    fb = behavior_for_fold(ds, 0, BehaviorConfig(k=50, index="flat", progress=False))
    test = ds.split(0, "test")
    assert len(fb.rows) == sum(t.length for t in test) == len(fb.probability)
    assert len(fb.model) == sum(t.length for t in ds.split(0, "train"))
    assert np.all((fb.probability > 0) & (fb.probability < 1))
    assert fb.calibration.brier < fb.calibration.base_rate_brier


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"k": 0}, r"BehaviorConfig.k=0 must be >= 1"),
        ({"prior_strength": 0.0}, r"prior_strength=0.0 must be > 0"),
        ({"prior_strength": float("nan")}, r"prior_strength=nan"),
        ({"index": "annoy"}, r"index='annoy' must be one of ivfpq\|flat"),
        ({"nprobe": 0}, r"nprobe=0 must be >= 1"),
        ({"pca_dims": 0}, r"pca_dims=0 must be >= 1"),
        ({"refine_factor": 0.5}, r"refine_factor=0.5 must be >= 1"),
        ({"threads": -1}, r"threads=-1 must be >= 0"),
    ],
)
def test_bad_config_fields_are_named(fields, message):
    with pytest.raises(ParameterError, match=message):
        BehaviorConfig(**fields)


def test_bad_inputs_are_named(world):
    x, a = world["x"][:2000], world["a"][:2000]
    mean, std = world["mean"], world["std"]
    fit = fit_behavior
    with pytest.raises(ParameterError, match=r"k=100 exceeds the 50 training states"):
        fit(x[:50], a[:50], mean=mean, std=std, config=BehaviorConfig(index="flat", progress=False))
    with pytest.raises(ParameterError, match=r"dimension 3 has mean=.*std=0.0"):
        fit(x, a, mean=mean, std=np.where(np.arange(30) == 3, 0.0, std), config=BehaviorConfig(k=5, progress=False))
    with pytest.raises(ParameterError, match=r"actions \(1999,\) must be \(2000,\)"):
        fit(x, a[:-1], mean=mean, std=std)
    with pytest.raises(ParameterError, match=r"actions must be action codes 0 \(none\)"):
        fit(x, np.full(2000, -1), mean=mean, std=std)
    with pytest.raises(ParameterError, match=r"pq_m=7 must divide the 16 searched dimensions"):
        fit(x, a, mean=mean, std=std, config=BehaviorConfig(k=5, pca_dims=16, pq_m=7, progress=False))
    with pytest.raises(ParameterError, match=r"nlist=4096 needs at least as many training states; there are 2000"):
        fit(x, a, mean=mean, std=std, config=BehaviorConfig(k=5, nlist=4096, progress=False))
    model = fit(x, a, mean=mean, std=std, config=BehaviorConfig(k=5, index="flat", progress=False))
    with pytest.raises(ParameterError, match=r"states \(4, 29\) must be \(n, 30\)"):
        model.action_probabilities(x[:4, :29])[:, 0]
    with pytest.raises(ParameterError, match=r"rows must be a 1-D array of row numbers in \[0, 2000\)"):
        model.action_probabilities(x, rows=np.array([2000]))[:, 0]
    with pytest.raises(ParameterError, match=r"bins=0 must be >= 1"):
        calibration(np.array([0.5]), np.array([1]), bins=0)
    with pytest.raises(ParameterError, match=r"p must be probabilities in \[0, 1\]"):
        calibration(np.array([1.5]), np.array([1]))


def test_each_kinds_share_of_the_neighbours_and_one_kind_is_the_laugh_probability() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3000, 3)).astype(np.float32)
    codes = np.where(x[:, 0] > 1, 1, np.where(x[:, 1] > 1, 2, 0)).astype(np.uint8)
    config = BehaviorConfig(k=20, prior_strength=2.0, index="flat", progress=False)
    model = fit_behavior(x, codes, mean=np.zeros(3), std=np.ones(3), config=config)
    p = model.action_probabilities(x[:500], kinds=2)
    ids = exact_neighbours(model, x[:500])
    for code in (1, 2):
        base = (np.sum(codes == code) + 1) / (len(codes) + 3)
        expected = ((codes[ids] == code).sum(axis=1) + 2.0 * base) / (20 + 2.0)
        np.testing.assert_allclose(p[:, code - 1], expected, rtol=1e-12)
    laughs = fit_behavior(x, (codes == 1).astype(np.uint8), mean=np.zeros(3), std=np.ones(3), config=config)
    base = (np.sum(codes == 1) + 1) / (len(codes) + 2)  # one kind: the laugh rate over laugh and none
    expected = ((codes[ids] == 1).sum(axis=1) + 2.0 * base) / (20 + 2.0)
    np.testing.assert_allclose(laughs.action_probabilities(x[:500])[:, 0], expected, rtol=1e-12)
