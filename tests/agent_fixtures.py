"""Helpers of the agent's tests."""

from __future__ import annotations

import csv
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import soundfile as sf

PAGE_RECORD = """() => {
    const d = window.bcDemo;
    const n = d.sent.reduce((a, f) => a + f.length, 0);
    const all = new Int16Array(n);
    let at = 0;
    for (const f of d.sent) { all.set(f, at); at += f.length; }
    const bytes = new Uint8Array(all.buffer);
    let text = "";
    for (let i = 0; i < bytes.length; i += 0x8000)
        text += String.fromCharCode.apply(null, bytes.subarray(i, i + 0x8000));
    return {rate: d.rate, decisions: d.decisions, errors: d.errors, ended: d.ended,
            pcm: btoa(text), shown: Number(document.getElementById("decisions").textContent),
            listed: Array.from(document.querySelectorAll("#onsets li")).map(li => Number(li.dataset.tms)),
            played: d.played, actions: d.actions, face: window.faceSeen || {},
            seen: document.getElementById("face").dataset.seen.split(" ")};
}"""
"""JS (a function) that returns what the demo page kept with ``?record=1``: its rate, the decisions it
showed, errors, the session's end, the PCM it sent (base64 of little-endian int16), what it listed,
played and showed on the face (the browser tests read it, in Chromium and in Firefox)"""


def user_audio(path: Path, seconds: float = 12.0) -> np.ndarray:
    audio, rate = sf.read(path, dtype="float32", always_2d=True)
    assert rate == 16000
    return np.asarray(audio[: int(seconds * rate), 0])


def kind_model_folder(folder: Path, kind: str, audio: np.ndarray, *, seed: int = 0) -> Path:
    """An untrained Q-network over none and the five backchannel kinds, saved as ``train`` saves a model folder.

    Its normalisation is the states of ``audio``, its last layer scaled so that Q moves with the user
    and its biases set so that each kind's advantage Q(k) - Q(none) is 0.2 on average over ``audio``:
    every kind is the best one somewhere, and most states have a kind worth acting on. The agent spec
    is what ``learn._train.agent_spec`` writes (the one action model, of five kinds, and the action names).
    """
    import torch

    from backchannel.actions import ACTION_KINDS, ActionModel, ActionsConfig
    from backchannel.config import FeatureConfig, config_hash, config_to_dict
    from backchannel.features import extract_states
    from backchannel.learn._checkpoint import save_network
    from backchannel.learn._networks import NetworkConfig, QNetwork

    states = torch.from_numpy(extract_states(audio))
    torch.manual_seed(seed)
    net = QNetwork(NetworkConfig(kind=kind, actions=len(ACTION_KINDS) + 1))  # type: ignore[arg-type]
    net.set_normalization(states.mean(0), states.std(0))
    last: Any = net.body[4] if kind == "mlp" else net.head[2]  # type: ignore[index]
    with torch.no_grad():
        last.weight.mul_(4.0)
        last.bias.zero_()
        q = (net(states[None])[0][0] if net.recurrent else net(states)[0]).numpy()
        bias = np.zeros(len(ACTION_KINDS) + 1, np.float32)
        bias[1:] = 0.2 - (q[:, 1:] - q[:, :1]).mean(axis=0)
        last.bias.copy_(torch.from_numpy(bias))
    model = ActionModel(ActionsConfig(actions=ACTION_KINDS))
    spec = {
        "features": config_to_dict(FeatureConfig()),
        "feature_config_hash": config_hash(FeatureConfig()),
        "step_s": 0.025,
        "action_model": model.to_dict(),
        "actions": list(model.names),
    }
    save_network(net, folder / "model", extra={"status": "finished", "agent": spec})
    return folder


def serve(run: Path, tmp_path: Path, *options: str) -> Iterator[int]:
    """``agent serve`` of ``run`` (with ``options``) in its own process on a free loopback port, its
    port yielded once it listens; stopped at the end (and after 240 s)."""
    port_file = tmp_path / "port"
    argv = [sys.executable, "-m", "backchannel", "agent", "serve", str(run), "--port", "0", *options]
    process = subprocess.Popen([*argv, "--lifetime", "240", "--port-file", str(port_file)])
    deadline = time.monotonic() + 120
    while not (port_file.exists() and port_file.read_text()):
        assert process.poll() is None, "the server exited before it listened"
        assert time.monotonic() < deadline, "the server did not start listening"
        time.sleep(0.05)  # polling the observable state (the port file), not a fixed wait
    yield int(port_file.read_text())
    process.terminate()
    assert process.wait(30) is not None


def serve_demo(run: Path, tmp_path: Path) -> Iterator[int]:
    """``agent serve --demo`` of ``run``, as :func:`serve`."""
    yield from serve(run, tmp_path, "--demo")


def assert_page_decided_as_agent(page: dict[str, Any], run: Path, sent: np.ndarray, threshold: float) -> None:
    """Every decision the demo page showed (action, onset, Q-values) and every laugh it listed are the
    in-process agent's on the PCM the page sent, at the page's rate."""
    from backchannel.agent import Agent

    agent = Agent(run, input_rate=page["rate"], seed=0, threshold=threshold)
    expected = agent.push(sent.astype(np.float32) / 32768)
    assert [(d["step"], d["action"], d["onset"]) for d in page["decisions"]] == [
        (d.step, "laugh" if d.laughing else "none", d.onset) for d in expected
    ]
    got_q = np.array([[d["q"]["none"], d["q"]["laugh"]] if d["q"] else [np.nan] * 2 for d in page["decisions"]])
    want_q = np.array([[d.q_silent, d.q_laugh] for d in expected])
    np.testing.assert_allclose(got_q, want_q, atol=2e-6)  # the messages round Q to 6 decimals
    onsets = [round(1000 * d.time_s) for d in expected if d.onset]
    assert onsets and page["listed"][::-1] == onsets  # the page lists every laugh it started, newest first


def agent_run_onsets(capsys: pytest.CaptureFixture[str], model: Path, wav: Path, out: Path) -> list[dict[str, str]]:
    """The rows of ``backchannel agent run`` (threshold 0: wherever a kind is ready) where a kind starts."""
    from cli_runner import run

    code, _, err = run(capsys, "agent", "run", str(model), "--audio", str(wav), "--out", str(out), "--threshold", "0")
    assert code == 0, err
    with out.open() as f:
        return [row for row in csv.DictReader(f) if row["kind_onset"]]


def assert_same_onsets(got: Sequence[Any], rows: list[dict[str, str]]) -> None:
    """The onsets an adapter gave (records with step, kind, time_s, q) are ``agent run``'s rows."""
    assert [(f.step, f.kind, f"{f.time_s:.3f}") for f in got] == [
        (int(r["step"]), r["kind_onset"], r["time_s"]) for r in rows
    ]
    for f, r in zip(got, rows, strict=True):  # the CSV writes Q to 6 significant digits
        want = {k: float(r["q_silent" if k == "none" else f"q_{k}"]) for k in f.q}
        assert f.q == pytest.approx(want, rel=1e-5, abs=1e-6)
