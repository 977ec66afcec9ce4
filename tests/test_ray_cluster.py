"""The toolkit on a real two-node Ray cluster: ``ray start --head`` and a second ``ray start --address``.

Both nodes (one CPU each) and every command that drives them run inside a network namespace of this
test's own whose only interface is loopback, so whatever Ray listens on is reachable from 127.0.0.1
alone (Ray's gRPC servers bind every interface of their namespace). The commands run with ``--ray``
give the bytes of the same commands without it (the RUN folders less the clock: the seconds column of
metrics.csv), and a worker node killed mid-job (its raylet and workers, SIGKILL) leaves the job to
finish on the other node, with the same bytes: Ray reruns the pieces that died with it.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from backchannel import _loopback as loopback
from backchannel._loopback import LoopbackCluster
from backchannel.sim import SimConfig, simulate_corpus

from tree import snapshot

pytestmark = pytest.mark.slow

ENV = loopback.ENV


@pytest.fixture(scope="module")
def cluster() -> Iterator[LoopbackCluster]:
    """A Ray head and one worker node (one CPU each) on the loopback of a namespace of their own."""
    with LoopbackCluster(workers=1) as c:
        assert c.alive_nodes() == 2
        yield c


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("raycorpus") / "c"
    simulate_corpus(root, config=SimConfig(dialogs=16, sessions=4, minutes=1.0), seed=2, workers=2)
    return root


def backchannel(*args: str) -> list[str]:
    return [sys.executable, "-m", "backchannel", *args]


def without_clock(run_root: Path) -> dict[str, str]:
    """Every file under ``run_root`` by hash, each metrics.csv less its seconds column (the clock)."""
    import csv
    import hashlib

    files = snapshot(run_root)
    for key in [k for k in files if k.endswith("metrics.csv")]:
        with (run_root / key).open() as f:
            rows = [[v for k, v in row.items() if k != "seconds"] for row in csv.DictReader(f)]
        files[key] = hashlib.sha256(repr(rows).encode()).hexdigest()
    return files


TRAIN = ["--model", "mlp,fc-lstm", "--fold", "0,1", "--batch", "64", "--no-tensorboard"]


def test_build_and_train_on_the_cluster_equal_the_local_bytes(
    cluster: LoopbackCluster, corpus: Path, tmp_path: Path
) -> None:
    """simulate corpus, dataset build (one file, and sharded float16), a 4-run training sweep and an
    evaluation with its truth, through the cluster: the local bytes."""
    address = cluster.address
    sim = ["simulate", "corpus", "--dialogs", "6", "--sessions", "3", "--minutes", "0.5", "--seed", "3"]
    subprocess.run(backchannel(*sim, str(tmp_path / "c-local")), env=ENV, check=True, capture_output=True)
    cluster.run(*backchannel(*sim, str(tmp_path / "c-ray"), "--ray", address))
    assert snapshot(tmp_path / "c-ray") == snapshot(tmp_path / "c-local")
    cluster.run(*backchannel(*sim, str(tmp_path / "c-ray-local"), "--ray", "local"))  # a Ray of its own
    assert snapshot(tmp_path / "c-ray-local") == snapshot(tmp_path / "c-local")

    local, on_ray = tmp_path / "d-local", tmp_path / "d-ray"
    subprocess.run(backchannel("dataset", "build", str(corpus), "--out", str(local)), env=ENV, check=True)
    cluster.run(*backchannel("dataset", "build", str(corpus), "--out", str(on_ray), "--ray", address))
    assert snapshot(on_ray) == snapshot(local)
    layout = ["--shard-rows", "20000", "--float16"]  # the state shards written side by side, by tasks too
    subprocess.run(
        backchannel("dataset", "build", str(corpus), "--out", str(local) + "-sh", *layout), env=ENV, check=True
    )
    cluster.run(*backchannel("dataset", "build", str(corpus), "--out", str(on_ray) + "-sh", *layout, "--ray", address))
    assert len(list(Path(str(on_ray) + "-sh", "shards").iterdir())) > 1
    assert snapshot(Path(str(on_ray) + "-sh")) == snapshot(Path(str(local) + "-sh"))

    sweep = [*TRAIN, "--samples", "4096", "--eval-every", "2048"]
    subprocess.run(backchannel("train", str(local), *sweep, "--out", str(tmp_path / "r-local")), env=ENV, check=True)
    done = cluster.run(*backchannel("train", str(local), *sweep, "--out", str(tmp_path / "r-ray"), "--ray", address))
    assert done.stderr.count("finished after") == 4
    assert len(list((tmp_path / "r-ray").iterdir())) == 4
    assert without_clock(tmp_path / "r-ray") == without_clock(tmp_path / "r-local")

    run = str(tmp_path / "r-local" / "mlp-double-dqn-fold0-seed0")  # its truth's rollouts as tasks
    evaluate = ["evaluate", run, "--dataset", str(local), "--truth", "--deployed", "1", "--bootstrap", "0"]
    evaluate += ["--fqe-updates", "50", "--fractions", "0.1"]  # one rate policy beside the greedy one is enough
    subprocess.run(backchannel(*evaluate, "--out", str(tmp_path / "e-local")), env=ENV, capture_output=True)
    cluster.run(*backchannel(*evaluate, "--out", str(tmp_path / "e-ray"), "--ray", address), check=False)
    assert (tmp_path / "e-local" / "results.json").exists()
    assert snapshot(tmp_path / "e-ray") == snapshot(tmp_path / "e-local")


def _wait_for(ready: Callable[[], bool], proc: subprocess.Popen[str], timeout: float = 120.0) -> None:
    """Poll what is on disk until ``ready()`` holds, while ``proc`` still runs."""
    deadline = time.monotonic() + timeout
    while not ready():
        assert proc.poll() is None, f"the job ended ({proc.returncode}) before the node was killed"
        assert time.monotonic() < deadline, "no work on disk in time"
        time.sleep(0.01)


def test_a_worker_node_killed_mid_job_leaves_the_same_bytes(
    cluster: LoopbackCluster, corpus: Path, tmp_path: Path
) -> None:
    """Kill the worker node during a dataset build, then during a training sweep: both finish, same bytes."""
    address = cluster.address
    local = tmp_path / "d-local"
    subprocess.run(backchannel("dataset", "build", str(corpus), "--out", str(local)), env=ENV, check=True)

    assert cluster.alive_nodes() == 2
    built = tmp_path / "d-killed"
    job = cluster.popen(*backchannel("dataset", "build", str(corpus), "--out", str(built), "--ray", address))
    _wait_for(lambda: len(list((built / ".shards").glob("*.json"))) >= 4, job)  # pieces done, more in flight
    cluster.kill_node(cluster.worker)
    _, err = job.communicate(timeout=300)
    assert job.returncode == 0, err[-3000:]
    assert snapshot(built) == snapshot(local)

    cluster.add_worker()
    sweep = [*TRAIN, "--samples", "60000", "--eval-every", "6000", "--sequences", "8", "--seq-len", "20"]
    subprocess.run(backchannel("train", str(local), *sweep, "--out", str(tmp_path / "r-local")), env=ENV, check=True)
    runs = tmp_path / "r-killed"
    job = cluster.popen(*backchannel("train", str(local), *sweep, "--out", str(runs), "--ray", address))

    def both_pieces_checkpointed() -> bool:  # the MLP stack and the FC-LSTM stack, one on each node
        started = {p.parent.parent.name.split("-")[0] for p in runs.glob("*/checkpoint/state.json")}
        return started == {"mlp", "fc"} and not list(runs.glob("*/status.json"))

    _wait_for(both_pieces_checkpointed, job)
    cluster.kill_node(cluster.worker)
    _, err = job.communicate(timeout=300)
    assert job.returncode == 0, err[-3000:]
    assert cluster.alive_nodes() == 1
    assert without_clock(runs) == without_clock(tmp_path / "r-local")
