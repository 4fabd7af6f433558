#!/usr/bin/env python3
"""A training run's logged loss and median gradient norm in blocks of updates, from its
metrics.jsonl (where the 50 000-update runs of docs/demo.md turn).
Usage: loss_blocks.py METRICS_JSONL FROM TO BLOCK"""
import json
import statistics
import sys


def main(path, lo, hi, block):
    with open(path) as f:
        rows = [json.loads(line) for line in f]
    for a in range(lo, hi, block):
        r = [m for m in rows if a < m["step"] <= a + block]
        if r:
            print(f"updates {a + 1}-{a + block}: {len(r)} logged, mean loss "
                  f"{statistics.mean(m['loss'] for m in r):.4f}, median grad norm "
                  f"{statistics.median(m['grad_norm'] for m in r):.3f}")


if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    main(sys.argv[1], *map(int, sys.argv[2:]))
