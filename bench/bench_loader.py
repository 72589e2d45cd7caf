"""Loader benchmark: batches per second of the shard loader (gather + prefetch thread).

    python -m bench.bench_loader --data DIR [--batch 16] [--batches 200]

Compare with the training step's consumption (bench.bench_train): the loader must deliver
at least 5x the batches per second the step consumes.
"""
from __future__ import annotations

import argparse
import time

from bench.common import emit, machine
from dtpp_jax.data import shards


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", required=True)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--batches", type=int, default=200)
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    dataset = shards.load_split(args.data, "train")
    load_s = time.perf_counter() - started
    rates = []
    for epoch in range(3):
        count, start = 0, time.perf_counter()
        for _ in shards.batches(dataset, args.batch, seed=0, epoch=epoch):
            count += 1
            if count >= args.batches:
                break
        rates.append(count / (time.perf_counter() - start))
    rates.sort()
    emit({"machine": machine(), "samples": len(dataset), "load_seconds": load_s,
          "batch": args.batch, "batches_per_second_median": rates[1],
          "samples_per_second_median": rates[1] * args.batch, "runs": rates}, args.out)


if __name__ == "__main__":
    main()
