"""The first stage's graph on three ANN libraries: usearch (what ``service/engine/match/routing.py`` uses),
hnswlib and faiss-cpu, on the same vectors: build time, query time, memory and recall of the nearest
``--k`` templates (by inner product) and of the objects they route to, against brute force.

The vectors are the router's global template vectors of banks written by ``bench_many_objects.py`` (the
real LM-O banks and synthetic copies); the queries are LM-O crops embedded by the model, projected the
same way. Each library builds an HNSW graph with the same parameters (connectivity 16, 64 candidates when
adding, 128 when searching), inner-product metric; usearch stores float16 (as the service does), the
others float32.

Usage: python benchmarks/bench_ann_libraries.py --banks NPZ ... [--queries 100] [--k 256]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_many_objects import real_queries
from service.config import Settings
from service.engine.match.bank import load_bank
from service.engine.match.matching import BankIndex
from service.engine.match.routing import ObjectRouter
from service.inference.onnx_model import FeatureModel

M, EF_ADD, EF_SEARCH = 16, 64, 128


def brute_force(vectors: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    scores = queries @ vectors.T
    top = np.argpartition(-scores, k - 1, axis=1)[:, :k]
    return np.take_along_axis(top, np.argsort(-np.take_along_axis(scores, top, axis=1), axis=1), axis=1)


def run_usearch(vectors, queries, k, threads):
    from usearch.index import Index

    index = Index(ndim=vectors.shape[1], metric="ip", dtype="f16", connectivity=M, expansion_add=EF_ADD,
                  expansion_search=EF_SEARCH)
    started = time.perf_counter()
    index.add(np.arange(len(vectors)), vectors, threads=threads)
    build = time.perf_counter() - started

    def search(q):
        return np.asarray(index.search(q, k, threads=1).keys, np.int64)
    return build, search, index.memory_usage


def run_hnswlib(vectors, queries, k, threads):
    import hnswlib

    index = hnswlib.Index(space="ip", dim=vectors.shape[1])
    index.init_index(max_elements=len(vectors), M=M, ef_construction=EF_ADD)
    index.set_num_threads(threads)
    started = time.perf_counter()
    index.add_items(vectors, np.arange(len(vectors)))
    build = time.perf_counter() - started
    index.set_ef(max(EF_SEARCH, k))
    index.set_num_threads(1)

    def search(q):
        return index.knn_query(q, k)[0][0].astype(np.int64)
    # hnswlib reports no size: vectors + level-0 links (2·M ids) + a label, per element
    return build, search, len(vectors) * (vectors.shape[1] * 4 + (2 * M + 1) * 4 + 8)


def run_faiss(vectors, queries, k, threads):
    import faiss

    faiss.omp_set_num_threads(threads)
    index = faiss.IndexHNSWFlat(vectors.shape[1], M, faiss.METRIC_INNER_PRODUCT)
    index.hnsw.efConstruction = EF_ADD
    started = time.perf_counter()
    index.add(vectors)
    build = time.perf_counter() - started
    index.hnsw.efSearch = max(EF_SEARCH, k)
    faiss.omp_set_num_threads(1)

    def search(q):
        return index.search(q[None], k)[1][0].astype(np.int64)
    return build, search, faiss.serialize_index(index).nbytes


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--banks", type=Path, nargs="+", required=True)
    parser.add_argument("--obj-ids", type=int, nargs="+", default=[1, 5, 6, 8])
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--k", type=int, default=256)
    parser.add_argument("--objects", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    settings = Settings()
    model = FeatureModel.load(settings.model)
    banks = [load_bank(path, model.hash, mmap=True) for path in args.banks]
    index = BankIndex.build([(str(k), str(k), bank.prepared) for k, bank in enumerate(banks)])
    router = ObjectRouter(objects=1, candidates_per_object=1, grid=banks[0].grid)
    router.add([], index)  # fits the global bases (and fills usearch's graph, unused here)
    vectors = np.concatenate([router.template_vectors(m) for m in index.masked])
    embedded, _ = real_queries(model, settings, args.obj_ids, args.queries)
    queries = np.stack([router.query_vector(q) for q in embedded])
    truth = brute_force(vectors, queries, args.k)
    owner = index.template_object

    def objects_of(rows):
        return list(dict.fromkeys(owner[rows]))[:args.objects]

    print(f"{len(vectors)} template vectors of {len(banks)} banks ({vectors.shape[1]}-d), {len(queries)} LM-O "
          f"queries, k = {args.k}, HNSW M={M} ef_add={EF_ADD} ef_search={max(EF_SEARCH, args.k)}; build on "
          f"{args.threads} threads, search on 1")
    print("| library | build s | memory MB | search p50 ms | recall@k | routed objects = brute force's |")
    print("|---|---|---|---|---|---|")
    for name, run in (("usearch", run_usearch), ("hnswlib", run_hnswlib), ("faiss-cpu", run_faiss)):
        build, search, nbytes = run(vectors, queries, args.k, args.threads)
        seconds, recall, same_objects = [], [], []
        for q, expected in zip(queries, truth):
            started = time.perf_counter()
            found = search(q)
            seconds.append(time.perf_counter() - started)
            recall.append(len(np.intersect1d(found, expected)) / args.k)
            same_objects.append(set(objects_of(found)) == set(objects_of(expected)))
        print(f"| {name} | {build:.1f} | {nbytes / 1e6:.0f} | {np.percentile(seconds, 50) * 1e3:.2f} | "
              f"{np.mean(recall) * 100:.1f} % | {np.mean(same_objects) * 100:.0f} % |", flush=True)


if __name__ == "__main__":
    main()
