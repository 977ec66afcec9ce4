"""Beyond one machine: Ray's overhead, sharded stores' memory and sampling speed, and an 850 h projection.

1. ``dataset build`` of the default simulated corpus (151 dialogs x 4.5 min, 11.3 h) on this
   machine's cores, then the same build with ``--ray`` on a real two-node Ray cluster (one CPU
   per node, on a loopback-only network namespace: :mod:`backchannel._loopback`), in the same run:
   the overhead of Ray as a fraction of the local time (goal <= 15 %), and the bytes compared.
2. The same corpus built as a sharded float16 store and as the single-file float32 store, each
   build in a child process whose whole process tree's resident memory is sampled every 0.1 s:
   the peak of the sum (goal for 100 h: <= 4 GiB, which a build of shards bounds by its shard size,
   not by the corpus). Then an MLP (Double DQN, batch 256) trains on each store, one thread, warm
   page cache, and the sampling speed on shards is a fraction of the single file's (goal >= 80 %).
3. From the measured costs per hour of audio: what 100 h and 850 h (CANDOR) would take on this
   machine and on a cluster, and their bytes; from the measured training speed (a whole ``train``
   call, its start-up included, so an upper bound per run): a sweep of 500 runs on 1, 4 and 16 nodes.

``--hours 100 --reference default`` measures the 100 h goal itself: the sharded float16 store is built
from a simulated corpus of 100 h (1,333 dialogs; its WAV is 23 GB), while the single-file float32
store that parts 1 and 2 compare against is built from the default corpus (11.3 h), because a
single file of 100 h (22 GiB of states, as many again in its build's pieces) would fill this
machine's 24 GiB of memory with resident pages. A batch samples 256 rows wherever they lie, so the
larger sharded store is, if anything, the slower to sample (more of its rows miss the caches).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

CACHE = Path(__file__).parent / ".cache"


def tree_rss(root: int) -> int:
    """Resident bytes of process ``root`` and all its descendants, now."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            status = Path(f"/proc/{entry}/status").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        pid, ppid = int(entry), int(fields.get("PPid", "0").strip() or 0)
        children.setdefault(ppid, []).append(pid)
        rss[pid] = int(fields.get("VmRSS", "0 kB").split()[0]) * 1024
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        todo += children.get(pid, [])
    return total


def run_measured(argv: list[str], env: dict[str, str] | None = None) -> tuple[float, int]:
    """Run ``argv``; (wall seconds, peak resident bytes of its process tree, sampled every 0.1 s)."""
    start = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak = [0]

    def watch() -> None:
        while proc.poll() is None:
            peak[0] = max(peak[0], tree_rss(proc.pid))
            time.sleep(0.1)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    _, err = proc.communicate()
    watcher.join()
    if proc.returncode not in (0, 1):
        raise RuntimeError(f"{argv}: {proc.returncode}\n{err[-2000:]}")
    return time.perf_counter() - start, peak[0]


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "backchannel", *args]


def snapshot(root: Path) -> dict[str, bytes]:
    import hashlib

    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).digest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def training_speed(dataset: Path, out: Path, samples: int) -> float:
    """Samples per second of an MLP Double DQN run (batch 256, one thread) on ``dataset``."""
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    subprocess.run(
        cli("train", str(dataset), "--model", "mlp", "--samples", str(samples), "--eval-every", str(samples),
            "--no-tensorboard", "--out", str(out)),
        check=True, capture_output=True,
    )  # fmt: skip
    return samples / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpus", type=Path, default=None, help="a corpus (default: the default simulated one)")
    parser.add_argument(
        "--hours", type=float, default=None, help="simulate a corpus of this many hours (4.5 min dialogs) instead"
    )
    parser.add_argument("--shard-rows", type=int, default=262_144, help="rows per shard (default: 2^18)")
    parser.add_argument("--samples", type=int, default=400_000, help="training samples per store")
    parser.add_argument("--skip-ray", action="store_true", help="leave out part 1 (needs root for ip netns)")
    parser.add_argument(
        "--reference",
        choices=("same", "default"),
        default="same",
        help="the corpus of the single-file float32 store (and of part 1): the same one, or the default "
        "simulated corpus (for a corpus whose single file would not fit in memory)",
    )
    args = parser.parse_args()
    from backchannel.dataset import Dataset
    from backchannel.sim import SimConfig, simulate_corpus

    def simulated(dialogs: int) -> Path:
        path = CACHE / ("sim-default" if dialogs == SimConfig().dialogs else f"sim-{dialogs}")
        if not (path / "corpus.toml").exists() or len(list(path.glob("sim*"))) < dialogs:
            sessions = max(5, dialogs // 30)
            simulate_corpus(path, config=SimConfig(dialogs=dialogs, sessions=sessions), seed=0, overwrite=True)
        return path

    corpus = args.corpus
    if corpus is None:
        corpus = simulated(SimConfig().dialogs if args.hours is None else round(args.hours * 60 / SimConfig().minutes))
    reference = simulated(SimConfig().dialogs) if args.reference == "default" else corpus
    from backchannel.corpus import read_corpus

    def corpus_hours(path: Path) -> float:
        return sum(d.duration for d in read_corpus(path).dialogs) / 3600

    hours, reference_hours = corpus_hours(corpus), corpus_hours(reference)
    work = CACHE / "scale"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    figures: dict[str, float] = {"hours": hours, "reference_hours": reference_hours}

    # 1. Ray's overhead on the two-node loopback cluster
    local = work / "local"
    local_s, local_peak = run_measured(cli("dataset", "build", str(reference), "--out", str(local)))
    figures.update(local_s=local_s, local_peak_gib=local_peak / 2**30)
    print(f"dataset build, {reference_hours:.1f} h, local on {len(os.sched_getaffinity(0))} cores: {local_s:.1f} s")
    if not args.skip_ray:
        from backchannel._loopback import ENV, LoopbackCluster

        with LoopbackCluster(workers=1) as cluster:
            on_ray = work / "ray"
            argv = cli("dataset", "build", str(reference), "--out", str(on_ray), "--ray", cluster.address)
            ray_s, _ = run_measured(["ip", "netns", "exec", cluster.namespace, *argv], env=ENV)
        same = snapshot(on_ray) == snapshot(local)
        overhead = (ray_s - local_s) / local_s
        figures.update(ray_s=ray_s, ray_overhead=overhead, ray_same_bytes=float(same))
        print(
            f"dataset build --ray, two nodes of one CPU on loopback: {ray_s:.1f} s; overhead {100 * overhead:+.1f} % "
            f"of the local time (goal <= 15 %); outputs {'byte-identical' if same else 'DIFFER'}"
        )
        shutil.rmtree(on_ray)

    # 2. sharded float16 against the single file: peak memory of the build, then sampling speed
    sharded = work / "sharded16"
    shard_s, shard_peak = run_measured(
        cli("dataset", "build", str(corpus), "--out", str(sharded), "--shard-rows", str(args.shard_rows), "--float16")
    )
    single, many = Dataset(local), Dataset(sharded)
    state_gib = {"single": single.states.nbytes / 2**30, "sharded16": many.states.nbytes / 2**30}
    figures.update(shard_s=shard_s, shard_peak_gib=shard_peak / 2**30, shards=len(many.manifest.shards or ()))
    print(
        f"build peak memory (process tree): single file ({reference_hours:.1f} h) {local_peak / 2**30:.2f} GiB for "
        f"{state_gib['single']:.2f} GiB of float32 states; sharded float16 ({hours:.1f} h) "
        f"{shard_peak / 2**30:.2f} GiB (goal <= 4 GiB) for {state_gib['sharded16']:.2f} GiB in "
        f"{figures['shards']:.0f} shards of <= {args.shard_rows:,} rows "
        f"({args.shard_rows * 209 * 2 / 2**20:.0f} MiB each); build {shard_s:.1f} s ({shard_s / hours:.2f} s per hour)"
    )
    for store in (single, many):
        store.states[:: max(1, len(store) // 2000)]  # warm
    speeds = {}
    for name, path in (("single", local), ("sharded16", sharded)):
        speeds[name] = training_speed(path, work / f"run-{name}", args.samples)
    ratio = speeds["sharded16"] / speeds["single"]
    figures.update(train_single=speeds["single"], train_sharded16=speeds["sharded16"], train_ratio=ratio)
    print(
        f"MLP Double DQN training (batch 256, one thread): single file {speeds['single']:,.0f} samples/s, "
        f"sharded float16 {speeds['sharded16']:,.0f} samples/s: {100 * ratio:.0f} % (goal >= 80 %)"
    )

    # 3. projection per hour of audio, from the sharded float16 build (the store a large corpus gets)
    per_hour_s = shard_s / hours
    rows_per_hour = len(many) / hours
    cores = len(os.sched_getaffinity(0))
    for target in (100, 850):
        gib32 = rows_per_hour * target * 209 * 4 / 2**30
        rows = rows_per_hour * target
        print(
            f"{target} h ({'measured above' if abs(target - hours) < 1 else 'projected'}): {rows / 1e6:,.0f} M "
            f"tuples, states {gib32:,.0f} GiB float32 / {gib32 / 2:,.0f} GiB float16, per-row arrays "
            f"{rows * 16 / 2**30:.1f} GiB; sharded float16 build {per_hour_s * target / 60:,.0f} min on these "
            f"{cores} cores, about {per_hour_s * target * cores / 64 / 60:.1f} min on 64 Ray CPUs "
            f"(plus reading the audio from the shared file system); a build of "
            f"{args.shard_rows:,}-row shards holds its workers' shards and the per-row maps, not the corpus's states"
        )
    # a sweep: runs of 1 M samples at the measured single-thread speed on the large store, one run per CPU
    run_s = 1_000_000 / speeds["sharded16"]
    for nodes in (1, 4, 16):
        cpus = 32 * nodes
        print(
            f"a sweep of 500 MLP runs of 1 M samples (projected): {500 * run_s / 3600:,.1f} CPU-hours at the "
            f"measured {speeds['sharded16']:,.0f} samples/s of one thread (an upper bound: a {args.samples:,}-sample "
            f"run's start-up scaled up with it); on {nodes} node(s) of 32 CPUs "
            f"({cpus} runs at once): {math.ceil(500 / cpus) * run_s / 60:,.0f} min"
        )
    figures.update(run_s=run_s)
    (work / "figures.json").write_text(json.dumps(figures, indent=1))
    shutil.rmtree(local)
    shutil.rmtree(sharded)


if __name__ == "__main__":
    main()
