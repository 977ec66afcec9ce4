"""Behavior policy pi_b(laugh | s) by k nearest neighbours: ANN libraries against exact search, and the goal.

Data: fold 0 of the dataset ``benchmarks/dataset.py`` builds (the default simulated corpus through the
real feature pipeline: about 2.58 M training and 0.67 M test states of 209 float32), standardised with
the fold's training statistics; ``--synthetic`` draws clustered, correlated 209-dim data of the same
size instead (a Gaussian mixture on a 24-dim latent space with per-dimension scales). ``--scale``
keeps that fraction of the training and test states.

1. The chosen configuration end to end (``fit_behavior`` + ``action_probabilities`` on every test state)
   on 2 threads, wall-clock against the goal (<= 300 s for 2.4 M + 0.6 M states, recall@k >= 0.95),
   plus its calibration on the test states for a few prior strengths.
2. Candidates on the same standardised states, k = 100: exact search (faiss flat, BLAS), faiss HNSW,
   hnswlib, MRPT (autotuned), faiss IVF-Flat, and the faiss IVF-PQ fast-scan + exact re-ranking the
   toolkit uses (with and without the PCA). Build time, query time for all test states (measured on a
   random 20,000 of them and scaled, except for step 1) and recall@k against exact numpy search on a
   sample of 2,000 test states.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from backchannel.evaluate import BehaviorConfig, calibration, exact_neighbours, fit_behavior, smoothed_probability

CACHE = Path(__file__).parent / ".cache"
K = 100
QUERY_SAMPLE = 20_000
RECALL_SAMPLE = 2_000


def synthetic(n_train: int, n_test: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Clustered, correlated states and actions whose laugh probability varies smoothly with the latent state."""
    rng = np.random.default_rng(seed)
    latent, clusters, dim = 24, 60, 209
    centres = rng.normal(0, 3, (clusters, latent))
    weights = rng.dirichlet(np.ones(clusters))
    mixing = rng.normal(size=(latent, dim)) / np.sqrt(latent)
    scales = 10 ** rng.uniform(-2, 2.5, dim)
    offsets = rng.normal(0, 100, dim)

    def draw(n: int) -> tuple[np.ndarray, np.ndarray]:
        states = np.empty((n, dim), np.float32)
        actions = np.empty(n, np.uint8)
        for start in range(0, n, 200_000):
            m = min(200_000, n - start)
            z = centres[rng.choice(clusters, m, p=weights)] + rng.normal(size=(m, latent))
            x = z @ mixing + 0.3 * rng.normal(size=(m, dim))
            states[start : start + m] = x * scales + offsets
            p = 1 / (1 + np.exp(-(1.5 * z[:, 0] - 0.8 * z[:, 1] - 7.5)))
            actions[start : start + m] = rng.random(m) < p
        return states, actions

    train, a_train = draw(n_train)
    test, a_test = draw(n_test)
    return train, a_train, test, a_test


def load(scale: float, use_synthetic: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, str]:
    """Training states, actions, test states, actions (raw float32) and the training mean/std, and a label."""
    dataset_path = CACHE / "dataset-bench"
    if not use_synthetic and (dataset_path / "manifest.json").exists():
        from backchannel.dataset import Dataset

        ds = Dataset(dataset_path)

        def rows(part: str) -> np.ndarray:
            r = np.concatenate([np.arange(t.offset, t.offset + t.length) for t in ds.split(0, part)])
            return r[: max(K + 1, int(len(r) * scale))]

        train, test = rows("train"), rows("test")
        mean, std = ds.normalization(0)
        x_train = np.asarray(ds.states[train])
        x_test = np.asarray(ds.states[test])
        label = f"{dataset_path.name}, fold 0 (the default simulated corpus)"
        return (
            x_train,
            np.asarray(ds.actions[train]),
            x_test,
            np.asarray(ds.actions[test]),
            np.stack([mean, std]),
            label,
        )
    if not use_synthetic:
        print(f"no dataset at {dataset_path} (run benchmarks/dataset.py); using synthetic clustered data")
    x_train, a_train, x_test, a_test = synthetic(int(2_400_000 * scale), int(600_000 * scale))
    stats = np.stack([x_train.mean(0, dtype=np.float64), x_train.std(0, dtype=np.float64)])
    return x_train, a_train, x_test, a_test, stats, "synthetic clustered, correlated 209-dim data"


def recall(found: np.ndarray, queries: np.ndarray, train: np.ndarray, kth: np.ndarray) -> float:
    """Share of ``found`` (n, K) whose exact distance is within the exact K-th distance (ties count)."""
    d = ((train[np.maximum(found, 0)].astype(np.float64) - queries[:, None, :].astype(np.float64)) ** 2).sum(axis=2)
    return float(((d <= kth[:, None] * (1 + 1e-5)) & (found >= 0)).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", type=float, default=1.0, help="fraction of the training and test states")
    parser.add_argument("--synthetic", action="store_true", help="synthetic clustered data instead of the dataset")
    parser.add_argument(
        "--candidates",
        default="exact,faiss-hnsw,hnswlib,mrpt,faiss-ivf,ivfpq-nopca,ivfpq",
        help="comma-separated candidates of step 2 (empty: only step 1)",
    )
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    import faiss

    faiss.omp_set_num_threads(args.threads)
    x_train, a_train, x_test, a_test, stats, label = load(args.scale, args.synthetic)
    mean, std = stats
    load1 = os.getloadavg()[0]
    print(
        f"load average before: {load1:.1f} (another busy process on the same cores slows every figure)\n"
        f"data: {label}: {len(x_train):,} training, {len(x_test):,} test states of {x_train.shape[1]}; "
        f"laughs {a_train.mean():.2%} / {a_test.mean():.2%}; {args.threads} threads"
    )

    # 1. the chosen configuration, end to end
    config = BehaviorConfig(k=K, threads=args.threads, progress=False)
    start, cpu = time.perf_counter(), time.process_time()
    model = fit_behavior(x_train, a_train, mean=mean, std=std, config=config)
    built = time.perf_counter() - start
    laughs, found = model.neighbour_counts(x_test)
    total, cpu = time.perf_counter() - start, time.process_time() - cpu
    rng = np.random.default_rng(0)
    picks = np.sort(rng.choice(len(x_test), min(RECALL_SAMPLE, len(x_test)), replace=False))
    start = time.perf_counter()
    exact = exact_neighbours(model, x_test[picks])
    exact_s = time.perf_counter() - start
    z_train = model.standardize(x_train)
    z_test = model.standardize(x_test)
    kth = ((z_train[exact[:, -1]].astype(np.float64) - z_test[picks].astype(np.float64)) ** 2).sum(axis=1)
    ids, _ = model.neighbours(x_test[picks])
    chosen_recall = recall(ids, z_test[picks], z_train, kth)
    print(
        f"chosen: ivfpq (PCA {config.pca_dims}, nprobe {config.nprobe}, refine x{config.refine_factor}), k={K}: "
        f"build {built:.0f} s, search {total - built:.0f} s, total {total:.0f} s wall, {cpu:.0f} s CPU "
        f"(goal <= 300 s{'' if args.scale == 1 else '; not at full scale'}), recall@{K} {chosen_recall:.4f} "
        f"(goal >= 0.95); numpy exact search of {len(picks):,} queries took {exact_s:.0f} s"
    )
    for alpha in (0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0):
        p = smoothed_probability(laughs, found, base_rate=model.base_rate, prior_strength=alpha)
        cal = calibration(p, a_test)
        print(
            f"  calibration, alpha={alpha:g}: Brier {cal.brier:.5f} (base rate {cal.base_rate_brier:.5f}), "
            f"log loss {cal.log_loss:.4f} (base rate {cal.base_rate_log_loss:.4f}), min pi_b {p.min():.1e}"
        )

    # 2. the candidates, same standardised states
    names = [c for c in args.candidates.split(",") if c]
    if not names:
        return
    del model
    sample = np.sort(rng.choice(len(x_test), min(QUERY_SAMPLE, len(x_test)), replace=False))
    print(f"\n| candidate | parameters | build s | query s (all {len(x_test):,}) | total s | recall@{K} |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")

    def row(name: str, params: str, build: float, query: Callable[[np.ndarray], np.ndarray]) -> None:
        found = query(z_test[picks])
        t = time.perf_counter()
        query(z_test[sample])
        q = (time.perf_counter() - t) * len(x_test) / len(sample)
        r = recall(found, z_test[picks], z_train, kth)
        print(f"| {name} | {params} | {build:.0f} | {q:.0f} | {build + q:.0f} | {r:.4f} |", flush=True)

    def timed(make: Callable[[], Any]) -> tuple[Any, float]:
        t = time.perf_counter()
        made = make()
        return made, time.perf_counter() - t

    dim = z_train.shape[1]
    for name in names:
        module = {"hnswlib": "hnswlib", "mrpt": "mrpt"}.get(name)
        if module is not None and importlib.util.find_spec(module) is None:
            print(f"| {name} | not installed (pip install {module}) | | | | |")
            continue
        if name == "exact":
            index, b = timed(lambda: _flat(faiss, z_train))
            row("exact (faiss IndexFlatL2)", "BLAS brute force", b, lambda q, i=index: i.search(q, K)[1])
        elif name == "faiss-hnsw":
            index, b = timed(lambda: _faiss_hnsw(faiss, z_train, 16, 40))
            for ef in (200, 300):
                index.hnsw.efSearch = ef
                row("faiss HNSW", f"M=16, efC=40, efSearch={ef}", b, lambda q, i=index: i.search(q, K)[1])
        elif name == "hnswlib":
            import hnswlib

            index, b = timed(lambda: _hnswlib(hnswlib, z_train, 16, 40, args.threads))
            for ef in (200, 300):
                index.set_ef(ef)
                row("hnswlib", f"M=16, efC=40, ef={ef}", b, lambda q, i=index: i.knn_query(q, K)[0].astype(np.int64))
        elif name == "mrpt":
            import mrpt

            index, b = timed(lambda: _mrpt(mrpt, z_train))
            for target in (0.9, 0.95):
                sub = index.subset(target)
                p = sub.parameters()
                row(
                    "MRPT",
                    f"autotuned to {target} (trees {p['n_trees']}, depth {p['depth']}, votes {p['votes']})",
                    b,
                    lambda q, i=sub: i.ann(q).astype(np.int64),
                )
        elif name == "faiss-ivf":
            nlist = min(2048, len(z_train) // 39)
            index, b = timed(lambda n=nlist: _ivf_flat(faiss, z_train, n))
            for nprobe in (16, 32):
                index.nprobe = nprobe
                row("faiss IVF-Flat", f"nlist={nlist}, nprobe={nprobe}", b, lambda q, i=index: i.search(q, K)[1])
        elif name in ("ivfpq", "ivfpq-nopca"):
            pca = None if name == "ivfpq-nopca" else 128
            t = time.perf_counter()
            m = fit_behavior(
                z_train,
                a_train,
                mean=np.zeros(dim),
                std=np.ones(dim),
                config=BehaviorConfig(pca_dims=pca, progress=False),
            )
            b = time.perf_counter() - t
            for nprobe in (16, 24, 32, 48):
                ivf = faiss.extract_index_ivf(m.index.base_index)
                ivf.nprobe = nprobe
                row(
                    "faiss IVF-PQ fast scan + re-rank (ours)",
                    f"{'no PCA' if pca is None else f'PCA {pca}'}, nlist={ivf.nlist}, 4-bit PQ{pca or dim}, "
                    f"refine x2, nprobe={nprobe}",
                    b,
                    lambda q, mm=m: mm.neighbours(q)[0],
                )
            del m
        else:
            raise SystemExit(f"unknown candidate {name!r}")
    print(f"\ncommand: python benchmarks/behavior.py{' --synthetic' if args.synthetic else ''} --scale {args.scale:g}")
    print(f"machine: {os.cpu_count()} cores, faiss {faiss.__version__}")


def _flat(faiss: Any, x: np.ndarray) -> Any:
    index = faiss.IndexFlatL2(x.shape[1])
    index.add(x)
    return index


def _faiss_hnsw(faiss: Any, x: np.ndarray, m: int, efc: int) -> Any:
    index = faiss.IndexHNSWFlat(x.shape[1], m)
    index.hnsw.efConstruction = efc
    index.add(x)
    return index


def _hnswlib(hnswlib: Any, x: np.ndarray, m: int, efc: int, threads: int) -> Any:
    index = hnswlib.Index(space="l2", dim=x.shape[1])
    index.init_index(max_elements=len(x), M=m, ef_construction=efc, random_seed=0)
    index.set_num_threads(threads)
    index.add_items(x)
    return index


def _mrpt(mrpt: Any, x: np.ndarray) -> Any:
    index = mrpt.MRPTIndex(x)
    index.build_autotune_sample(None, K, n_test=100, trees_max=100)
    return index


def _ivf_flat(faiss: Any, x: np.ndarray, nlist: int) -> Any:
    index = faiss.IndexIVFFlat(faiss.IndexFlatL2(x.shape[1]), x.shape[1], nlist)
    index.cp.seed = 0
    index.train(x[np.random.default_rng(0).choice(len(x), min(len(x), 100 * nlist), replace=False)])
    index.add(x)
    return index


if __name__ == "__main__":
    main()
