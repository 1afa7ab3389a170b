"""Benchmark of the place database's exact search (``vpr.runtime.placedb``) against faiss ``IndexFlatIP``.

    .venv/bin/python bench/placedb.py                                   # 10k and 100k entries, d=256, one core
    .venv/bin/python bench/placedb.py --sizes 10000,1000000 --queries 50

Prints a markdown table per database size: single-query latency (median ms over ``--queries`` queries, through
``PlaceDB.query``, i.e. including building the ``Match`` records) and throughput (million database vectors
scanned per second) for PlaceDB with float32 and float16 storage and for faiss; batch-of-64 throughput
(``query_batch`` / ``index.search`` of 64 queries); and PlaceDB float32 / faiss throughput ratios (1.0 = as
fast as faiss). faiss is optional (``pip install faiss-cpu``): without it its columns are left out.

Threads: ``main()`` sets OPENBLAS_NUM_THREADS, OMP_NUM_THREADS, MKL_NUM_THREADS (and friends) to ``--threads``
unless they are already set, *before* it imports numpy; faiss gets ``faiss.omp_set_num_threads``. A script
that calls ``vpr.baselines.placedb_timing.run()`` must set those variables itself before it imports numpy.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
from collections.abc import Sequence

from vpr.baselines.placedb_timing import BATCH, import_faiss, run, table
from vpr.runtime import THREAD_VARIABLES


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: parse, pin the thread counts, then import numpy and run."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="10000,100000", help="database sizes, comma-separated")
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--queries", type=int, default=200, help="single queries timed per size")
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="BLAS / OpenMP threads")
    args = parser.parse_args(argv)
    if args.queries < 1 or args.k < 1 or args.dim < 1 or args.threads < 1:
        parser.error("--queries, --k, --dim and --threads must be >= 1")
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        parser.error(f"--sizes must be comma-separated integers, got {args.sizes!r}")
    if not sizes or min(sizes) < 1:
        parser.error(f"--sizes must be positive integers, got {args.sizes!r}")

    numpy_was_loaded = "numpy" in sys.modules
    for var in THREAD_VARIABLES:
        os.environ.setdefault(var, str(args.threads))
    import numpy as np

    faiss = import_faiss()
    print(
        f"PlaceDB exact search, d={args.dim}, k={args.k}, {args.queries} single queries, batch {BATCH}; "
        f"numpy {np.__version__}, OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}, "
        f"{platform.machine()} x{os.cpu_count()}"
    )
    if numpy_was_loaded:
        print("note: numpy was imported before main(), so the thread variables may not have taken effect")
    if faiss is None:
        print("faiss is not installed (pip install faiss-cpu): its columns are skipped")
    else:
        print(f"faiss {faiss.__version__}, omp threads {args.threads}")
    print()
    print(table(run(sizes, args.dim, args.queries, args.k, args.threads)))


if __name__ == "__main__":
    main()
