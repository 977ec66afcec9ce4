"""The browser demo in Firefox: Debian's firefox-esr, driven through Marionette (its own automation
protocol, no geckodriver), its microphone Firefox's fake device, its speakers a PulseAudio null sink.

Firefox opens an AudioContext only at the microphone's rate and runs its audio graph only with an
output device, which a headless machine lacks: the test starts its own PulseAudio daemon with a null
sink (its socket in the test's own folder). The decisions the page shows must be exactly those of the
in-process :class:`Agent` on the PCM the page sent at the context's own rate, which the server
resampled. (Chromium's test, ``test_browser.py``, also compares with ``agent run`` on a WAV it
streams; Firefox's fake microphone is a tone, not a file.)
"""

from __future__ import annotations

import base64
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agent_fixtures import PAGE_RECORD, assert_page_decided_as_agent, serve_demo

FIREFOX = shutil.which("firefox-esr") or shutil.which("firefox")
SECONDS = 6.0  # of decisions the test waits for (real time: the page streams at the microphone's pace)
THRESHOLD = 0.0  # the policy chooses to laugh at every state: the onsets are the gate's and the draws'

marionette = pytest.importorskip("marionette_driver.marionette", reason="marionette_driver is installed by `make test`")
if FIREFOX is None or shutil.which("pulseaudio") is None:  # `make test` installs both (test-system-deps)
    pytest.skip("no firefox-esr or pulseaudio (make test-system-deps installs them)", allow_module_level=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def null_sink(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """A PulseAudio daemon of this test alone (a null sink; it exits 30 s after its last client)."""
    home, runtime = tmp_path / "home", tmp_path / "xdg"
    home.mkdir()
    runtime.mkdir(mode=0o700)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    monkeypatch.delenv("PULSE_SERVER", raising=False)
    daemon = subprocess.Popen(
        [
            "pulseaudio",
            "--daemonize=no",
            "-n",  # no default configuration: only the modules named here
            "--exit-idle-time=30",
            "--load=module-null-sink sink_name=null",
            "--load=module-native-protocol-unix",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 30
    while not (runtime / "pulse" / "native").exists():  # its socket: the daemon is ready
        assert daemon.poll() is None, "pulseaudio exited before it listened"
        assert time.monotonic() < deadline, "pulseaudio did not start"
        time.sleep(0.05)
    yield
    daemon.terminate()
    assert daemon.wait(30) is not None


def browse(port: int, log: Path) -> dict[str, Any]:
    """Open the demo in headless Firefox, stream until SECONDS of decisions came back, stop; what the page kept."""
    client = marionette.Marionette(
        bin=FIREFOX,
        headless=True,
        port=free_port(),
        startup_timeout=120,
        gecko_log=str(log),  # Firefox's own output (else gecko.log in the working directory)
        prefs={
            "media.navigator.streams.fake": True,
            "media.navigator.permission.disabled": True,
            "media.autoplay.default": 0,
            "media.autoplay.block-webaudio": False,
        },
    )
    try:
        client.start_session()
        client.navigate(f"http://127.0.0.1:{port}/?record=1&threshold={THRESHOLD}")
        client.find_element("css selector", "#start").click()

        def page(script: str) -> Any:
            return client.execute_script(script, sandbox=None)  # the page's own globals (window.bcDemo)

        deadline = time.monotonic() + 150
        while page("return window.bcDemo.decisions.length") < SECONDS * 40:
            assert page("return window.bcDemo.errors") == [], page("return window.bcDemo.errors")
            assert time.monotonic() < deadline, f"the page's state: {page('return window.bcDemo.state')}"
            time.sleep(0.1)  # polling the page's observable state, not a fixed wait
        page("window.bcDemo.stop()")
        deadline = time.monotonic() + 30
        while page("return window.bcDemo.state") != "ended":
            assert time.monotonic() < deadline, "the session did not end"
            time.sleep(0.1)
        kept: dict[str, Any] = page(f"return ({PAGE_RECORD})()")
        kept["agent"] = page("return navigator.userAgent")
    finally:
        client.delete_session()
        client.cleanup()
    return kept


# marionette_driver's own probe of Firefox's port while it starts leaves sockets to the collector
@pytest.mark.filterwarnings("ignore:Exception ignored in. <socket.socket:pytest.PytestUnraisableExceptionWarning")
def test_the_demo_in_firefox_decides_as_the_agent_on_what_it_sent(
    runs: dict[str, Path], tmp_path: Path, null_sink: None
) -> None:
    port_folder = tmp_path / "server"
    port_folder.mkdir()
    server = serve_demo(runs["fc-lstm"], port_folder)
    port = next(server)
    try:
        page = browse(port, tmp_path / "gecko.log")
    finally:
        next(server, None)
    sent = np.frombuffer(base64.b64decode(page["pcm"]), dtype="<i2")
    assert "Firefox" in page["agent"]
    assert page["errors"] == []
    assert page["rate"] in (44100, 48000)  # the device's own rate: the server resampled it
    steps = len(page["decisions"])
    assert steps >= SECONDS * 40 and page["ended"]["steps"] == steps and page["shown"] == steps
    assert np.abs(sent).max() > 1000  # Firefox's fake microphone sent its tone, not silence

    assert_page_decided_as_agent(page, runs["fc-lstm"], sent, THRESHOLD)
