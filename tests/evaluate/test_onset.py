"""The onset hazard chosen by held-out log-loss: it finds a real signal, and it keeps the constant without one."""

from __future__ import annotations

import numpy as np
import pytest

from backchannel.errors import ParameterError
from backchannel.evaluate._onset import OnsetConfig, fit_onset_hazard, onset_features


def synthetic(n: int, signal: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rare onsets (about 2 %) whose log-odds rise with the first feature by ``signal``; the true hazard too."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, 6)).astype(np.float32)
    true = 1 / (1 + np.exp(-(-4.2 + signal * x[:, 0])))
    return x, (rng.random(n) < true).astype(np.float64), true


def test_a_real_signal_is_found_and_calibrated() -> None:
    x, y, true = synthetic(60_000, 1.5)
    held = np.arange(len(y)) >= 48_000
    hazard = fit_onset_hazard(x, y, held, OnsetConfig(mlp_epochs=3))
    assert hazard.kind in ("logistic", "mlp")
    losses = hazard.validation_log_loss
    assert losses[hazard.kind] < losses["constant"]
    # the chosen hazard tracks the true one (a logistic in x[:, 0]) and is calibrated on average
    x_new, _, true_new = synthetic(20_000, 1.5, seed=1)
    p = hazard.predict(x_new)[:, 0]  # one kind: P(laugh onset)
    assert np.corrcoef(np.log(p), np.log(true_new))[0, 1] > 0.95
    assert p.mean() == pytest.approx(true_new.mean(), rel=0.15)


def test_without_a_signal_the_constant_is_kept_or_matched() -> None:
    x, y, _ = synthetic(40_000, 0.0)
    held = np.arange(len(y)) >= 32_000
    hazard = fit_onset_hazard(x, y, held, OnsetConfig(model="logistic"))
    p = hazard.predict(x)[:, 0]
    # L2-regularised: with no signal the hazard is nearly flat at the base rate
    assert p.std() / p.mean() < 0.2
    assert p.mean() == pytest.approx(y.mean(), rel=0.1)


def test_several_kinds_are_classes_of_one_fit() -> None:
    """Over none and K = 3 kinds the fit finds which kind each state starts (kind 2 where x0 is high, 3 where
    x1 is), and a constant's share of each kind is the data's."""
    rng = np.random.default_rng(0)
    x = rng.standard_normal((60_000, 6)).astype(np.float32)
    logits = np.stack([np.full(len(x), -4.0), -4.0 + 1.5 * x[:, 0], -4.0 + 1.5 * x[:, 1]], axis=1)
    full = np.concatenate([np.zeros((len(x), 1)), logits], axis=1)
    p_true = np.exp(full) / np.exp(full).sum(axis=1, keepdims=True)
    y = (rng.random(len(x))[:, None] > np.cumsum(p_true, axis=1)).sum(axis=1)
    held = np.arange(len(y)) >= 48_000
    hazard = fit_onset_hazard(x, y, held, OnsetConfig(model="logistic"), kinds=3)
    p = hazard.predict(x)
    assert p.shape == (len(x), 3) and np.all(p.sum(axis=1) < 1)
    for kind in (1, 2):
        assert np.corrcoef(np.log(p[:, kind]), np.log(p_true[:, kind + 1]))[0, 1] > 0.95
    constant = fit_onset_hazard(x, y, held, OnsetConfig(model="constant"), kinds=3).predict(x[:1])
    np.testing.assert_allclose(constant[0], (np.bincount(y, minlength=4)[1:] + 1) / (len(y) + 4))


def test_named_models_and_bad_settings() -> None:
    x, y, _ = synthetic(5_000, 1.0)
    held = np.arange(len(y)) >= 4_000
    constant = fit_onset_hazard(x, y, held, OnsetConfig(model="constant"))
    assert constant.kind == "constant" and set(constant.validation_log_loss) == {"constant"}
    assert np.ptp(constant.predict(x)) == 0
    with pytest.raises(ParameterError, match="validation share"):
        fit_onset_hazard(x, y, np.zeros(len(y), bool))
    with pytest.raises(ParameterError, match="must be one of"):
        OnsetConfig(model="forest")  # type: ignore[arg-type]


def test_features_carry_the_time_since_the_last_laugh() -> None:
    states = np.zeros((3, 2), np.float32)
    f = onset_features(states, np.array([0, 40, 10**6]), np.zeros(2), np.ones(2))
    assert f.shape == (3, 4)
    assert f[0, 2] == 0 and f[1, 2] == pytest.approx(np.log(2)) and f[2, 2] == pytest.approx(np.log(101))
