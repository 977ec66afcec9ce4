"""Off-policy estimators' speed: step-wise WIS over every window of 0.6 M steps, and SCOPE-RL's SNPDIS.

Synthetic data with the evaluation split's shapes: 60 trajectories of 1,000-30,000 steps, 0.6 M
steps in all; rewards 0.1-0.4 (a slowly drifting level plus noise), pi_b(laugh) about 0.015 and
the logged actions drawn from it; a target policy that laughs at about 2% of the steps with 0.95 on
its chosen action (the paper's target policies); H = 200, gamma = 0.99.

1. ``step_wis`` over all ~0.6 M windows, without the interval (goal: <= 2 s), then with the
   200-resample bootstrap, then every other estimator once (with a synthetic q_hat).
2. SCOPE-RL 0.2.1's ``SelfNormalizedPDIS`` on the same equal-length windows of the first
   trajectories (``--scope-windows``, default 100,000 windows: SCOPE-RL holds five arrays of
   n_windows * H values, ~2 GB here, ~10 GB for all 0.6 M). It runs in its own environment,
   ``.venv-scope``, since it pulls in d3rlpy 2.8.1, which pins gymnasium 1.0. It gets the windows
   materialised as (n_windows * H) rows, untimed; its timed call is ``estimate_policy_value``. Ours
   is timed on the per-step arrays of the same trajectories. SCOPE-RL's estimate is eq. 6 up to the
   1e-10 it adds to each step's mean weight, so the values differ by about 1e-10 / mean(rho_t)
   relative; ours with that 1e-10 added is printed too, to show it is the whole difference.

Creating ``.venv-scope`` (the Makefile does not yet)::

    python3 -m venv .venv-scope
    .venv-scope/bin/python -m pip install --upgrade pip
    .venv-scope/bin/pip install torch==2.13.0     # the CPU build kept on disk, before anything pulls CUDA
    .venv-scope/bin/pip install scope-rl==0.2.1

Run: ``.venv/bin/python benchmarks/ope.py`` (``--help`` for the sizes).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from backchannel.evaluate import _ope, _ope_kernels
from backchannel.evaluate._ope import ESTIMATORS, OPEConfig, OPEData, OPEResult, step_wis

ROOT = Path(__file__).resolve().parent.parent
SCOPE_PYTHON = Path(os.environ.get("BACKCHANNEL_SCOPE_PYTHON", ROOT / ".venv-scope" / "bin" / "python"))

SCOPE_CODE = """
import json, sys, time
import numpy as np
from scope_rl.ope.discrete import SelfNormalizedPDIS

data = np.load(sys.argv[1])
horizon, gamma, repeats = int(data["horizon"]), float(data["gamma"]), int(data["repeats"])
lengths = data["lengths"]
cut = np.cumsum(lengths)[:-1]
def windows(x):
    parts = [np.lib.stride_tricks.sliding_window_view(p, horizon, axis=0) for p in np.split(x, cut)]
    parts = [p.swapaxes(-1, -2) if p.ndim == 3 else p for p in parts]
    return np.concatenate(parts).reshape(-1, *x.shape[1:])
action = windows(data["actions"].astype(np.int64))
reward = windows(data["rewards"])
pscore = windows(data["behavior_taken"])
dist = windows(data["target_probs"])
estimator = SelfNormalizedPDIS()
times = []
for _ in range(repeats):
    start = time.perf_counter()
    value = estimator.estimate_policy_value(
        step_per_trajectory=horizon, action=action, reward=reward, pscore=pscore,
        evaluation_policy_action_dist=dist, gamma=gamma,
    )
    times.append(time.perf_counter() - start)
print(json.dumps({"value": float(value), "seconds": min(times), "windows": int(action.size // horizon)}))
"""


def synthetic(rng: np.random.Generator, *, n_trajectories: int = 60, steps: int = 600_000) -> OPEData:
    """Evaluation rows shaped like the test split (see the module docstring)."""
    raw = rng.uniform(1_000, 30_000, n_trajectories)
    lengths = np.maximum(1_000, np.round(raw * steps / raw.sum())).astype(np.int64)
    lengths[np.argmax(lengths)] += steps - lengths.sum()
    n = int(lengths.sum())
    drift = np.repeat(rng.uniform(0.15, 0.35, n_trajectories), lengths)
    rewards = np.clip(drift + rng.normal(0, 0.04, n), 0.1, 0.4)
    behavior = np.clip(rng.lognormal(np.log(0.015), 0.4, n), 0.002, 0.2)
    actions = (rng.random(n) < behavior).astype(np.int8)
    chosen = rng.random(n) < 0.02  # the target policy's laugh decisions
    target = np.where(chosen, 0.95, 0.05)
    q_hat = np.stack([rewards / 0.01, rewards / 0.01 + rng.normal(0, 1, n)], axis=1)
    events = rng.poisson(0.02, n).astype(np.float64)  # for the causal estimators
    return OPEData.binary(rewards, actions, target, behavior, lengths, events=events, q_hat=q_hat)


def timed(fn: Callable[[], OPEResult], repeats: int) -> tuple[float, OPEResult]:
    """The best wall time of ``repeats`` calls, and the result."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def subset(data: OPEData, windows: int, horizon: int) -> OPEData:
    """The first trajectories whose full windows add up to at least ``windows``."""
    per = np.maximum(data.lengths - horizon + 1, 0)
    keep = int(np.searchsorted(np.cumsum(per), windows) + 1)
    rows = int(data.lengths[:keep].sum())
    assert data.actions is not None and data.target_probs is not None
    return OPEData(
        data.rewards[:rows],
        data.target_taken[:rows],
        data.behavior_taken[:rows],
        data.lengths[:keep],
        actions=data.actions[:rows],
        target_probs=data.target_probs[:rows],
    )


def with_scope_epsilon(data: OPEData, config: OPEConfig) -> float:
    """Our eq. 6 with SCOPE-RL's denominator, n (mean_i rho_t + 1e-10), from our log-space sums.

    sum_i rho r / (n (mean rho + eps)) = S_r / (S + n eps e^-M) with S = sum e^(log rho - M).
    """
    stats = _ope._stats(data, config, _ope_kernels.STEP, data.rewards[None], data.log_ratios)
    c = _ope_kernels.combine(stats, np.ones((1, data.n_trajectories)))
    with np.errstate(over="ignore"):
        denominator = c.total[0] + c.alive[0] * 1e-10 * np.exp(-c.top[0])
    return float((c.sums[0, 0] / denominator) @ config.gamma ** np.arange(config.horizon))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600_000, help="evaluation steps in all")
    parser.add_argument("--trajectories", type=int, default=60)
    parser.add_argument("--scope-windows", type=int, default=100_000, help="windows given to SCOPE-RL")
    parser.add_argument("--repeats", type=int, default=3, help="timings are the best of this many")
    args = parser.parse_args()

    data = synthetic(np.random.default_rng(0), n_trajectories=args.trajectories, steps=args.steps)
    config = OPEConfig(n_bootstrap=0)
    step_wis(subset(data, 1, 200), config)  # compile (or load the cache) outside the timings

    seconds, result = timed(lambda: step_wis(data, config), args.repeats)
    print(
        f"step-WIS, {data.n_trajectories} trajectories, {data.n_steps:,} steps, "
        f"{result.n_windows:,} windows of H=200: {seconds:.2f} s (goal <= 2 s); "
        f"V = {result.value:.4f}, ESS last/min = {result.ess_last:.1f}/{result.ess_min:.1f}"
    )
    boot_seconds, boot = timed(lambda: step_wis(data, OPEConfig(n_bootstrap=200)), 1)
    print(
        f"step-WIS with 200 bootstrap resamples of trajectories: {boot_seconds:.2f} s; "
        f"95% CI [{boot.ci_low:.4f}, {boot.ci_high:.4f}]"
    )
    for name, estimate in ESTIMATORS.items():
        if name == "step_wis":
            continue
        s, r = timed(functools.partial(estimate, data, config), 1)
        print(f"  {name:16s} {s:6.2f} s   V = {r.value:.4f}")

    if not SCOPE_PYTHON.exists():
        print(f"SCOPE-RL: {SCOPE_PYTHON} is missing (see this file's docstring to create .venv-scope)")
        return
    small = subset(data, args.scope_windows, 200)
    ours_seconds, ours = timed(lambda: step_wis(small, config), args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "windows.npz"
        np.savez(
            path,
            rewards=small.rewards,
            actions=small.actions,
            target_probs=small.target_probs,
            behavior_taken=small.behavior_taken,
            lengths=small.lengths,
            horizon=200,
            gamma=config.gamma,
            repeats=args.repeats,
        )
        done = subprocess.run(
            [str(SCOPE_PYTHON), "-W", "ignore", "-c", SCOPE_CODE, str(path)],
            capture_output=True,
            text=True,
            check=False,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
    if done.returncode != 0:
        raise SystemExit(f"SCOPE-RL failed ({done.returncode}):\n{done.stderr[-3000:]}")
    scope = json.loads(done.stdout.strip().splitlines()[-1])
    assert scope["windows"] == ours.n_windows
    ours_value = ours.value
    difference = abs(scope["value"] - ours_value) / abs(ours_value)
    print(
        f"SCOPE-RL 0.2.1 SelfNormalizedPDIS on the same {scope['windows']:,} windows of H=200 "
        f"({small.n_trajectories} trajectories): V = {scope['value']:.12f}, ours {ours_value:.12f}, "
        f"relative difference {difference:.1e}"
    )
    corrected = with_scope_epsilon(small, config)
    print(
        f"  ours with SCOPE-RL's +1e-10 in each step's mean weight: V = {corrected:.12f}, "
        f"relative difference {abs(scope['value'] - corrected) / abs(corrected):.1e}"
    )
    print(
        f"  time: SCOPE-RL {scope['seconds']:.2f} s, ours {ours_seconds:.3f} s: "
        f"ours is {scope['seconds'] / ours_seconds:.0f}x faster"
    )


if __name__ == "__main__":
    main()
