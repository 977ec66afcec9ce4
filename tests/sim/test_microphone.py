"""The one user microphone: the environment and both truths hear the world with the policy's feature config.

The references are independent of the microphone: the same dialog's audio rendered by the simulator's
own renderer (or read from the recorded corpus) and run through the batch extractor ``extract_states``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backchannel import FeatureConfig, extract_states
from backchannel.errors import ParameterError
from backchannel.sim import (
    BackchannelEnv,
    BackchannelVectorEnv,
    CallablePolicy,
    PolicyView,
    SimConfig,
    StepOut,
    branch_values_many,
    deployed_values_many,
    simulate_corpus,
    simulate_dialogs,
)
from backchannel.sim._corpus import mix, render_steps
from backchannel.sim._people import session_persons
from backchannel.sim._render import RenderState

SMALL = SimConfig(dialogs=2, sessions=1, minutes=0.25)
OTHER_EARS = [
    FeatureConfig(n_mfcc=8),  # another state width: 14 frame features x 11 functionals
    FeatureConfig(mel_scale="htk", f0_min=75.0),  # the default width, other values
]


class _Listener:
    """Never laughs (so the world does not depend on what it hears); keeps every view it is shown."""

    needs_observation = True

    def __init__(self) -> None:
        self.views: list[PolicyView] = []

    def reset(self, n: int) -> None:
        self.views = []

    def __call__(self, view: PolicyView) -> np.ndarray:
        assert view.observation is not None
        self.views.append(PolicyView(view.observation.copy(), view.hidden, view.user, view.t.copy()))
        return np.zeros(len(view.user))


def _user_channel(
    config: SimConfig, seed: int, session: int, render_seed: np.ndarray, outs: list[StepOut]
) -> np.ndarray:
    """The user's (person 0's) microphone of one row's steps, rendered afresh."""
    pair = session_persons(config, seed, session)
    render = RenderState(np.array([[[p.f0, *p.formants] for p in pair]]), render_seed[None])
    return mix(render_steps(render, outs, config), config.crosstalk)[0, 0]


@pytest.mark.parametrize("features", OTHER_EARS, ids=["n_mfcc=8", "htk"])
def test_the_deployed_truth_hears_the_user_with_the_policys_features(features: FeatureConfig) -> None:
    listener = _Listener()
    deployed_values_many([CallablePolicy(listener)], config=SMALL, dialogs=1, seed=4, agent=1, features=features)
    seen = np.concatenate([v.observation for v in listener.views if v.observation is not None])
    # the deployed truth's dialog 0 renders with the seed (seed, 9, dialog); each call follows one rendered step
    render_seed = np.random.SeedSequence([4, 9, 0]).generate_state(2, np.uint64)
    audio = _user_channel(SMALL, 4, 0, render_seed, [v.hidden for v in listener.views])
    reference = extract_states(audio, config=features)
    ready = features.window_frames - 1  # calls before the first full second see zeros
    assert seen.shape == (SMALL.n_steps - 1, features.n_state_features)
    np.testing.assert_array_equal(seen[ready:], reference)
    assert not seen[:ready].any()
    default = extract_states(audio)
    assert default.shape != reference.shape or not np.array_equal(default, reference)


@pytest.mark.parametrize("features", OTHER_EARS, ids=["n_mfcc=8", "htk"])
def test_the_branch_truth_replays_the_recording_with_the_policys_features(features: FeatureConfig) -> None:
    listener = _Listener()
    start = 300
    branch_values_many(
        [CallablePolicy(listener)], config=SMALL, seed=6, dialogs=[1], starts=[[start]], rollouts=1, horizon=20,
        features=features,
    )  # fmt: skip
    recorded = simulate_dialogs(SMALL, 6, [1])[0].channels[0]  # the user (person 0) as the corpus recorded them
    reference = extract_states(recorded, config=features)
    replayed = [
        (int(v.t[0]), v.observation[0]) for v in listener.views if v.observation is not None and v.t[0] <= start
    ]
    assert len(replayed) == 40  # the warm-up (40 steps by default) watched, every step of it up to the branch
    for t, state in replayed:  # the state at step t holds the frames of steps t - 40 .. t - 1
        np.testing.assert_array_equal(state, reference[t - features.window_frames])
    default = extract_states(recorded)
    assert default.shape != reference.shape or not np.array_equal(default, reference)


def test_the_environment_observes_with_its_feature_config() -> None:
    features = OTHER_EARS[0]
    env = BackchannelEnv(minutes=0.25, features=features)
    obs, _ = env.reset(seed=2)
    observations = [obs] + [env.step(0)[0] for _ in range(60)]
    assert env.observation_space.shape == (features.n_state_features,)
    assert all(env.observation_space.contains(o) for o in observations)
    assert env._dialogs is not None
    from backchannel.sim._env import _Dialogs

    replay = _Dialogs(env.config, 1, [int(np.random.default_rng(2).integers(2**31))], features)
    mic = []
    for _ in range(len(observations) + features.window_frames - 1):
        replay.advance(np.zeros(1, np.int64))
        mic.append(replay.microphone.last[0])
    np.testing.assert_array_equal(np.array(observations), extract_states(np.concatenate(mic), config=features))
    vector = BackchannelVectorEnv(2, minutes=0.25, features=features)
    assert vector.reset(seed=0)[0].shape == (2, features.n_state_features)


def test_ears_of_another_step_are_refused_naming_the_field() -> None:
    with pytest.raises(ParameterError, match="hop_length"):
        BackchannelEnv(minutes=0.25, features=FeatureConfig(hop_length=320, frame_length=640))


def test_the_evaluations_truth_job_referees_on_the_datasets_features(tmp_path: Path) -> None:
    """``evaluate`` hands the dataset's ``[features]`` to both truths (``dataset_features``)."""
    from backchannel.dataset import Dataset, DatasetConfig, build_dataset
    from backchannel.evaluate._truth import TruthJob, dataset_features, simulated_origin, truth_points

    features = OTHER_EARS[0]
    config = SimConfig(dialogs=2, sessions=1, minutes=0.5)
    simulate_corpus(tmp_path / "c", config=config, seed=5, workers=1)
    build_dataset(
        tmp_path / "c",
        tmp_path / "d",
        config=DatasetConfig(features=features, folds="speaker"),
        warn=lambda m: None,
        workers=1,
    )
    ds = Dataset(tmp_path / "d")
    assert dataset_features(ds) == features and ds.manifest.counts.state_dim == features.n_state_features
    origin = simulated_origin(ds)
    trajectories = ds.trajectories[:1]
    points = truth_points(trajectories, origin, per_trajectory=1, horizon=20)
    window, deployed = _Listener(), _Listener()
    TruthJob(
        [CallablePolicy(window)], [[CallablePolicy(deployed)]], trajectories, points, origin,
        rollouts=1, dialogs=1, horizon=20, gamma=0.99, reward=ds.reward_config, features=dataset_features(ds),
    ).result()  # fmt: skip
    for heard in (window, deployed):
        widths = {v.observation.shape[1] for v in heard.views if v.observation is not None}
        assert widths == {features.n_state_features}
