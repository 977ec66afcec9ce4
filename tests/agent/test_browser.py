"""The browser demo in a real browser: Debian's Chromium, driven by Playwright, its microphone a WAV.

The page streams a simulated user's channel through the microphone path (getUserMedia → AudioWorklet →
PCM16 frames → WebSocket) to ``agent serve --demo``. The decisions it shows must be exactly those of
the in-process :class:`Agent` on the PCM the page sent, and close to ``agent run`` on the WAV itself:
the browser's capture path resamples, so the Q-values agree closely rather than bit for bit. With a
model of five kinds the page's face must nod, smile and hum "mm-hmm" during those decisions.
"""

from __future__ import annotations

import base64
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import soundfile as sf
import soxr
from scipy.signal import correlate

from agent_fixtures import PAGE_RECORD, assert_page_decided_as_agent, serve_demo, user_audio
from backchannel.agent import Agent

CHROMIUM = os.environ.get("BACKCHANNEL_CHROMIUM", "/usr/bin/chromium")
THRESHOLD = 0.0  # the policy chooses to laugh at every state: the onsets are the gate's and the draws'
SECONDS = 6.0  # of decisions the test waits for (real time: the page streams at the microphone's pace)

playwright_api = pytest.importorskip("playwright.sync_api", reason="Playwright is installed by `make test`")
if shutil.which(CHROMIUM) is None:  # `make test` installs it (test-system-deps); elsewhere the test cannot run
    pytest.skip(f"no Chromium at {CHROMIUM} (make test-system-deps installs it)", allow_module_level=True)


@pytest.fixture
def demo_server(runs: dict[str, Path], tmp_path: Path) -> Iterator[int]:
    yield from serve_demo(runs["fc-lstm"], tmp_path)


@pytest.fixture
def kind_demo_server(kind_runs: dict[str, Path], tmp_path: Path) -> Iterator[int]:
    yield from serve_demo(kind_runs["fc-lstm"], tmp_path)


ENOUGH = f"() => window.bcDemo.decisions.length >= {int(SECONDS * 40)}"
FACE = """() => {
    // each kind seen as the face renders it: the head's animation, the mouth's shape, the hum played
    const face = document.getElementById("face");
    const head = getComputedStyle(document.getElementById("head")).animationName;
    const mouth = document.getElementById("mouth").dataset.shape;
    const seen = (window.faceSeen = window.faceSeen || {});
    const action = face.dataset.action;
    if (action === "nod" && head === "nod") seen.nod = true;
    if (action === "head_shake" && head === "shake") seen.head_shake = true;
    if (action === "smile" && mouth === "smile") seen.smile = true;
    if (action === "verbal" && window.bcDemo.played.some((p) => p.kind === "verbal")) seen.verbal = true;
    return Boolean(seen.nod && seen.smile && seen.verbal);
}"""


def browse(port: int, wav: Path, screenshot: Path, until: str = ENOUGH) -> dict[str, Any]:
    """Open the demo with the WAV as the microphone, stream until ``until`` holds (JS), stop; what the page kept."""
    args = [
        "--use-fake-ui-for-media-stream",
        "--use-fake-device-for-media-stream",
        f"--use-file-for-fake-audio-capture={wav}",
        "--autoplay-policy=no-user-gesture-required",
    ]
    with playwright_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=args)
        try:
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{port}/?record=1&threshold={THRESHOLD}", timeout=60_000)
            page.click("#start")
            page.wait_for_function(until, timeout=150_000, polling=50 if until is FACE else 100)
            page.evaluate("window.bcDemo.stop()")
            page.wait_for_function("window.bcDemo.state === 'ended'", timeout=30_000, polling=100)
            page.screenshot(path=str(screenshot))
            kept = page.evaluate(PAGE_RECORD)
        finally:
            browser.close()
    kept["pcm"] = np.frombuffer(base64.b64decode(kept["pcm"]), dtype="<i2")
    return kept


def scores(decisions: list[Any]) -> np.ndarray:
    """laugh score's logit, Q(laugh) - Q(none), of the steps with a state (NaN before)."""
    return np.array([np.nan if d["q"] is None else d["q"]["laugh"] - d["q"]["none"] for d in decisions])


def test_the_browser_demo_decides_as_agent_run(runs: dict[str, Path], demo_server: int, tmp_path: Path) -> None:
    voice = user_audio(runs["wav"], 30.0)  # longer than the page streams: no capture spans the loop point
    wav = tmp_path / "user.wav"
    sf.write(wav, voice, 16000, subtype="PCM_16")
    page = browse(demo_server, wav, tmp_path / "demo.png")

    assert page["errors"] == []
    sent, rate = page["pcm"], page["rate"]
    steps = len(page["decisions"])
    assert steps >= SECONDS * 40 and page["ended"]["steps"] == steps and page["shown"] == steps
    assert (tmp_path / "demo.png").stat().st_size > 0

    # 1. what the page shows is exactly the agent on what the page sent (at the browser's rate)
    assert_page_decided_as_agent(page, runs["fc-lstm"], sent, THRESHOLD)

    # 2. and close to `agent run` on the WAV, from the moment the browser's capture began
    heard = soxr.resample(sent.astype(np.float32) / 32768, rate, 16000)
    looped = np.concatenate([voice, voice])  # the fake microphone loops its file
    lag = int(np.argmax(correlate(looped[: len(voice) + len(heard)], heard, mode="valid", method="fft")))
    reference = looped[lag : lag + len(heard)]
    fidelity = np.corrcoef(heard[: len(reference)], reference[: len(heard)])[0, 1]
    assert fidelity > 0.95, f"the capture path changed the audio (correlation {fidelity:.3f})"
    offline = Agent(runs["fc-lstm"], seed=0).push(reference)
    n = min(len(offline), steps)
    live, want = scores(page["decisions"][:n]), np.array([d.q_laugh - d.q_silent for d in offline[:n]])
    ready = ~np.isnan(live) & ~np.isnan(want)
    assert ready.sum() > 150
    agreement = np.corrcoef(live[ready], want[ready])[0, 1]
    assert agreement > 0.9, f"the page's laugh scores follow agent run's with correlation {agreement:.3f}"


def test_the_face_nods_smiles_and_hums_with_a_model_of_five_kinds(
    runs: dict[str, Path], kind_runs: dict[str, Path], kind_demo_server: int, tmp_path: Path
) -> None:
    from backchannel.actions import ACTION_KINDS

    wav = tmp_path / "user.wav"
    sf.write(wav, user_audio(runs["wav"], 30.0), 16000, subtype="PCM_16")
    page = browse(kind_demo_server, wav, tmp_path / "face.png", until=FACE)

    assert page["errors"] == [] and page["actions"] == ["none", *ACTION_KINDS]
    assert page["face"] == {**page["face"], "nod": True, "smile": True, "verbal": True}
    assert {"nod", "smile", "verbal"} <= set(page["seen"])
    # the decisions shown are the in-process agent's on what the page sent, kind for kind
    agent = Agent(kind_runs["fc-lstm"], input_rate=page["rate"], seed=0, threshold=THRESHOLD)
    expected = agent.push(page["pcm"].astype(np.float32) / 32768)
    assert [(d["step"], d["action"], d["onset"], d["choice"]) for d in page["decisions"]] == [
        (d.step, d.action, d.kind_onset is not None, d.choice) for d in expected
    ]
    assert all(d["q"] is None or list(d["q"]) == page["actions"] for d in page["decisions"])
    # a sound at every onset of an audible kind (a laugh, an "mm-hmm"), none for the silent ones
    audible = [(d["action"], d["t_ms"]) for d in page["decisions"] if d["onset"] and d["action"] in ("laugh", "verbal")]
    assert [(p["kind"], p["t_ms"]) for p in page["played"]] == audible
