"""The simulated corpus (reproducible, resumable, readable), its audio, the Gymnasium environment and
ground truth (b)."""

from __future__ import annotations

import filecmp
import subprocess
import tomllib
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from backchannel import DataError, extract_frames
from backchannel.corpus import read_corpus, summarize
from backchannel.sim import (
    ENV_ID,
    HIDDEN,
    BackchannelEnv,
    BackchannelVectorEnv,
    CallablePolicy,
    Estimate,
    Never,
    Oracle,
    RandomBouts,
    SimConfig,
    branch_value,
    branch_values_many,
    simulate_corpus,
)

from tree import cli, kill_when, python

SMALL = SimConfig(dialogs=4, sessions=2, minutes=0.75)


def _same_tree(a: Path, b: Path) -> None:
    """Every file and folder (hidden ones too) the same, byte for byte."""
    assert sorted(p.relative_to(a) for p in a.rglob("*")) == sorted(p.relative_to(b) for p in b.rglob("*"))
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    for rel in files_a:
        assert filecmp.cmp(a / rel, b / rel, shallow=False), rel


@pytest.fixture(scope="module")
def corpus_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "corpus"
    simulate_corpus(out, config=SMALL, seed=5, workers=1)
    return out


def test_byte_identical_whatever_the_worker_count(corpus_dir: Path, tmp_path: Path) -> None:
    again = tmp_path / "two_workers"
    simulate_corpus(again, config=SMALL, seed=5, workers=2, batch=1)
    _same_tree(corpus_dir, again)
    other = tmp_path / "other_seed"
    simulate_corpus(other, config=SMALL, seed=6, workers=1)
    assert not filecmp.cmp(corpus_dir / "sim1_000" / "S1_A.wav", other / "sim1_000" / "S1_A.wav", shallow=False)


def test_the_corpus_reads_like_any_corpus(corpus_dir: Path) -> None:
    corpus = read_corpus(corpus_dir)
    assert corpus.format == "folder" and len(corpus) == 4 and corpus.sessions == ["S1", "S2"]
    assert not corpus.all_problems()
    summary = summarize(corpus)
    assert summary["connection_events"]["missing"] == [] or summary["connection_events"]["missing"] == ["laugh"]
    hidden = np.load(corpus_dir / HIDDEN / "sim1_000.npz")
    assert hidden["engagement"].shape == (SMALL.n_steps, 2) and hidden["ce"].shape == (SMALL.n_steps,)
    assert "_hidden" not in {d.id for d in corpus}  # the pipeline never reads it


def test_existing_output_is_refused(corpus_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="complete .*--overwrite"):
        simulate_corpus(corpus_dir, config=SMALL, seed=5)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(DataError, match="not a corpus"):
        simulate_corpus(tmp_path / "junk", config=SMALL)


def test_overwrite_replaces_only_a_simulated_corpus(capsys, corpus_dir: Path, tmp_path: Path) -> None:
    """--overwrite deletes a simulated corpus and nothing else: an unrelated folder, a corpus the
    simulator did not write, a simulated corpus with someone's files in it are refused, unchanged."""
    import shutil

    from backchannel.corpus import FolderCorpusWriter

    from cli_runner import run
    from tree import snapshot

    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "thesis.tex").write_text("years of work\n")
    other = tmp_path / "recorded"
    FolderCorpusWriter(other, name="recorded")
    mixed = tmp_path / "mixed"
    shutil.copytree(corpus_dir, mixed)
    (mixed / "notes.txt").write_text("mine\n")
    for target, message in ((junk, "is not a corpus"), (other, "written by backchannel.sim"), (mixed, "notes.txt")):
        before = snapshot(tmp_path)
        code, _, err = run(
            capsys, "simulate", "corpus", str(target), "--dialogs", "2", "--minutes", "0.2", "--overwrite"
        )
        assert code == 2 and "Traceback" not in err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and str(target) in lines[0] and message in lines[0]
        assert snapshot(tmp_path) == before
    replaced = tmp_path / "replaced"
    shutil.copytree(corpus_dir, replaced)
    code, _, _ = run(
        capsys,
        "simulate",
        "corpus",
        str(replaced),
        "--dialogs",
        "2",
        "--sessions",
        "1",
        "--minutes",
        "0.2",
        "--overwrite",
        "--workers",
        "1",
    )
    assert code == 0 and len(read_corpus(replaced)) == 2


def test_killed_generation_resumes_to_the_same_corpus(corpus_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    code = (
        "from backchannel.sim import SimConfig, simulate_corpus\n"
        f"simulate_corpus({str(out)!r}, config=SimConfig(dialogs=4, sessions=2, minutes=0.75),"
        " seed=5, workers=1, batch=1)\n"
    )
    kill_when(python(code), lambda: (out / "sim1_001").exists())
    done = sorted(p.name for p in out.iterdir() if p.name.startswith("sim"))
    assert 1 <= len(done) < 4, done
    simulate_corpus(out, config=SMALL, seed=5, workers=2)
    _same_tree(corpus_dir, out)


@pytest.mark.parametrize("written", [1, 3])
def test_killed_cli_generation_resumes_to_the_same_bytes(corpus_dir: Path, tmp_path: Path, written: int) -> None:
    """``backchannel simulate corpus`` killed -9 once ``written`` dialog folders are on disk (all four
    dialogs are one batch, listed in corpus.toml together: the rerun writes over the folders), then
    run again: every file, the hidden truth included, the same bytes as an uninterrupted run.

    Also left in the folder, as a kill inside a write would leave them: the temporaries of corpus.toml,
    of a dialog folder, of a folder being replaced and of a hidden truth file. The rerun removes them.
    """
    out = tmp_path / "killed"
    argv = cli("simulate", "corpus", str(out), "--dialogs", "4", "--sessions", "2", "--minutes", "0.75", "--seed", "5")
    kill_when([*argv, "--workers", "1"], lambda: len([p for p in out.glob("sim*") if p.is_dir()]) >= written)
    assert tomllib.loads((out / "corpus.toml").read_text()).get("dialogs", {}) == {}  # killed before it listed any
    (out / ".corpus.toml.k1ll3d.tmp").write_text("[dialogs]\n")
    (out / ".sim2_000.k1ll3d.tmp").mkdir()
    (out / ".sim2_000.k1ll3d.tmp" / "S2_A.wav").write_bytes(b"RIFF")
    (out / ".sim1_000.old").mkdir()
    (out / HIDDEN / ".sim1_000.npz.k1ll3d.tmp").write_bytes(b"PK")
    subprocess.run([*argv, "--workers", "2"], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _same_tree(corpus_dir, out)


def test_laughs_are_high_pitched_bursts(tmp_path: Path) -> None:
    """In the rendered audio, the toolkit's own pitch tracker hears laughs well above the person's speech."""
    simulate_corpus(tmp_path / "c", config=SimConfig(dialogs=3, sessions=1, minutes=2.5), seed=5, workers=2)
    corpus = read_corpus(tmp_path / "c")
    laugh_f0, speech_f0 = [], []
    for d in corpus:
        for s in d.speakers:
            f = extract_frames(s.audio.read())
            voiced = f[:, 14] > 0
            for kind, sink in (("laugh", laugh_f0), ("utterance", speech_f0)):
                for e in s.of(kind):  # type: ignore[arg-type]
                    a, b = int(e.start / 0.025), int(e.end / 0.025)
                    sel = voiced[a:b]
                    sink += list(f[a:b, 14][sel] / np.median(f[voiced, 14]))
    assert len(laugh_f0) > 20
    assert np.median(laugh_f0) > 1.4 * np.median(speech_f0)


def test_gymnasium_environment() -> None:
    env = gym.make(ENV_ID, minutes=0.5)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (209,) and obs.dtype == np.float32 and info["step"] == 40  # 1 s of history first
    total_ce, truncated, steps = 0, False, 0
    while not truncated:
        obs, reward, terminated, truncated, info = env.step(1 if steps % 200 == 0 else 0)
        assert not terminated and np.isfinite(obs).all() and reward >= 0
        total_ce += info["ce"]
        steps += 1
    assert steps == SimConfig(minutes=0.5).n_steps - 40 and total_ce > 0
    again = BackchannelEnv(minutes=0.5)
    obs2, _ = again.reset(seed=3)
    np.testing.assert_array_equal(obs2, env.reset(seed=3)[0])  # seeded


def test_vector_environment_runs_many_dialogs_at_once() -> None:
    venv = BackchannelVectorEnv(8, minutes=0.25)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (8, 209) and len(set(info["dialog_seed"])) == 8
    n_steps = SimConfig(minutes=0.25).n_steps - 40
    for _ in range(n_steps):
        obs, reward, terminated, truncated, info = venv.step(np.zeros(8, np.int64))
        assert reward.shape == (8,) and not terminated.any()
    assert truncated.all()
    obs, reward, terminated, truncated, info = venv.step(np.zeros(8, np.int64))  # next-step autoreset
    assert not truncated.any() and (reward == 0).all()


def test_branch_rollouts_of_the_recorded_behaviour_match_the_recording() -> None:
    """Ground truth (b) is unbiased: the behaviour model's rollouts average to the recorded values."""
    c = SimConfig(dialogs=8, minutes=2.0)
    starts = np.arange(80, c.n_steps - 10, 97)
    diffs = []
    for d in range(8):
        r = branch_value(None, config=c, seed=2, dialog=d, starts=starts, rollouts=4)
        diffs.append(r.values.mean() - r.recorded.mean())
    gap = Estimate.of(diffs)
    assert gap.low < 0 < gap.high, gap
    dialogs, many = list(range(8)), [starts] * 8
    oracle = branch_values_many([Oracle(c)], config=c, seed=2, dialogs=dialogs, starts=many, rollouts=4)[0]
    never = branch_values_many([Never()], config=c, seed=2, dialogs=dialogs, starts=many, rollouts=4)[0]
    gain = np.concatenate([o.values.mean(1) - n.values.mean(1) for o, n in zip(oracle, never, strict=True)])
    assert Estimate.of(gain).low > 0


def test_several_policies_sharing_one_recording_pass_get_what_each_gets_alone() -> None:
    c = SimConfig(dialogs=3, minutes=1.0)
    starts = [np.arange(80, c.n_steps - 300, 301)] * 3
    kw = {"config": c, "seed": 5, "dialogs": [0, 1, 2], "starts": starts, "rollouts": 2}
    together = branch_values_many([Oracle(c), None, Never()], **kw)
    for policy, result in zip([Oracle(c), None, Never()], together, strict=True):
        (alone,) = branch_values_many([policy], **kw)
        for a, b in zip(alone, result, strict=True):
            assert np.array_equal(a.values, b.values) and np.array_equal(a.recorded, b.recorded)


def test_rollouts_sharing_streams_get_what_each_gets_in_its_own() -> None:
    """The truth keeps rollouts with one history as one row of the world, voices and extractor and
    forks them where their actions part: the values are those of every rollout on its own row, bit
    for bit -- with policies that watch the user's audio, and more streams than the world's response
    hazard has entries (an array whose length once passed for a per-row one)."""
    from backchannel.sim._world import response_hazard

    c = SimConfig(dialogs=3, minutes=1.0)
    weights = np.random.default_rng(0).normal(size=209).astype(np.float32) * 0.02

    def policies() -> list[object]:
        return [
            None,
            Never(),
            RandomBouts(c, fraction=0.05, seed=1),
            RandomBouts(c, fraction=0.4, seed=1),
            Oracle(c),
            lambda obs: 1 / (1 + np.exp(-(obs @ weights) - 2)),  # watches the states
        ]

    starts = [np.arange(100, c.n_steps - 250, 150)] * 3
    kw = {"config": c, "seed": 3, "dialogs": [0, 1, 2], "starts": starts, "rollouts": 3, "horizon": 120}
    assert 6 * 3 * len(starts[0]) * 3 > len(response_hazard(c))
    shared = branch_values_many(policies(), **kw)
    alone = branch_values_many(policies(), share_streams=False, **kw)
    for per_shared, per_alone in zip(shared, alone, strict=True):
        for a, b in zip(per_shared, per_alone, strict=True):
            assert np.array_equal(a.values, b.values) and np.array_equal(a.recorded, b.recorded)
    spread = np.concatenate([r.values.ravel() for r in shared[3]]) - np.concatenate(
        [r.values.ravel() for r in shared[1]]
    )
    assert np.abs(spread).max() > 0  # the policies' rollouts did part


def test_a_forked_world_row_retraces_its_parent() -> None:
    from backchannel.sim._people import session_persons
    from backchannel.sim._world import World, response_hazard

    c = SimConfig(dialogs=2, minutes=1.0)
    n = len(response_hazard(c))  # a row count equal to a shared array's length
    pairs = [session_persons(c, 0, i % 2) for i in range(n)]
    world = World(c, pairs, list(range(n)))
    reference = World(c, pairs + [pairs[7], pairs[n - 1]], list(range(n)) + [7, n - 1])
    for _ in range(30):
        world.step()
        reference.step()
    world.fork(np.array([7, n - 1]))
    assert world.n == n + 2
    for _ in range(400):
        a, b = world.step(), reference.step()
        assert np.array_equal(a.ce, b.ce) and np.array_equal(a.engagement, b.engagement)
        assert np.array_equal(a.laughing[[7, n - 1]], a.laughing[[n, n + 1]])


def test_env_observation_is_the_extractors_state_of_the_user_microphone() -> None:
    """The observation is exactly what the toolkit's extractor makes of the user's microphone."""
    from backchannel import extract_states

    env = BackchannelEnv(minutes=0.25)
    first, _ = env.reset(seed=11)
    assert env._dialogs is not None
    mic = []  # the warm-up's audio is inside the extractor; replay the whole dialog to collect it
    replay = BackchannelEnv(minutes=0.25)
    replay.reset(seed=11)
    observations = [first]
    for _ in range(100):
        obs, *_ = env.step(0)
        observations.append(obs)
    # rebuild the microphone signal of the same dialog step by step
    from backchannel.sim._env import _Dialogs

    dialogs = _Dialogs(env.config, 1, [env._dialogs and int(np.random.default_rng(11).integers(2**31))])
    for _ in range(140):
        dialogs.advance(np.zeros(1, np.int64))
        mic.append(dialogs.microphone.last[0])
    batch = extract_states(np.concatenate(mic))
    np.testing.assert_array_equal(np.array(observations), batch[: len(observations)])


def test_several_deployed_policies_in_one_world_get_what_each_gets_alone() -> None:
    """Rows of one world, but each policy its own dialogs' randomness and its own action draws."""
    from backchannel.sim import deployed_values_many

    c = SimConfig(dialogs=4, minutes=0.75)

    def listening() -> CallablePolicy:  # hears the user's microphone: laughs while MFCC 1's mean is high
        return CallablePolicy(lambda obs: np.where(obs[:, 11] > np.median(obs[:, 11]), 0.3, 0.01))

    makers = [listening, lambda: None, Never, lambda: Oracle(c)]
    kw = {"config": c, "dialogs": 3, "seed": 4, "sessions": [2], "agent": 0}
    together = deployed_values_many([m() for m in makers], **kw)
    assert together.shape == (4, 3)
    for make, row in zip(makers, together, strict=True):
        np.testing.assert_array_equal(deployed_values_many([make()], **kw)[0], row)
    assert not np.array_equal(together[0], together[2])  # the listening policy acts


def test_both_roles_in_one_deployed_world_draw_what_one_world_per_role_draws() -> None:
    """The truth deploys both roles in one call (agent per dialog): the values of one call per role."""
    from backchannel.sim import RandomBouts, deployed_values_many

    c = SimConfig(dialogs=4, minutes=0.5)

    def policies() -> list[object]:
        return [None, Never(), RandomBouts(c, fraction=0.1), Oracle(c)]

    kw = {"config": c, "seed": 3, "sessions": [0, 1]}
    first = deployed_values_many(policies(), dialogs=4, agent=0, **kw)
    second = deployed_values_many(policies(), dialogs=4, agent=1, first_dialog=4, **kw)
    both = deployed_values_many(policies(), dialogs=8, agent=[0] * 4 + [1] * 4, **kw)
    np.testing.assert_array_equal(both, np.concatenate([first, second], axis=1))
    assert not np.array_equal(first, second)  # the roles' dialogs are independent
