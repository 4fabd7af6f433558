#!/usr/bin/env python3
"""Paired training-loss difference of two runs of the same curriculum seed (the same batches,
noise and times): mean of (A - B) over the steps both logged, by quarters, with a 95 % normal
half-width. Usage: paired_loss.py A/metrics.jsonl B/metrics.jsonl [LAMBDA]

With LAMBDA, LAMBDA * ag_crop_loss is taken off each run's logged loss first, so a run trained
with the crop-grounding term (lambda_ag_crop = LAMBDA) is compared on L_pi0 alone."""
import json
import math
import sys


def losses(path, lam=0.0):
    with open(path) as f:
        return {r["step"]: r["loss"] - lam * r.get("ag_crop_loss", 0.0)
                for r in map(json.loads, f) if "loss" in r}


def main(a_path, b_path, lam=0.0):
    a, b = losses(a_path, lam), losses(b_path, lam)
    steps = sorted(set(a) & set(b))
    if len(steps) < 8:
        sys.exit(f"only {len(steps)} common logged steps")
    q = len(steps) // 4
    for i in range(4):
        part = steps[i * q:(i + 1) * q] if i < 3 else steps[3 * q:]
        d = [a[s] - b[s] for s in part]
        m = sum(d) / len(d)
        sd = math.sqrt(sum((x - m) ** 2 for x in d) / (len(d) - 1))
        mean_a = sum(a[s] for s in part) / len(part)
        mean_b = sum(b[s] for s in part) / len(part)
        print(f"steps {part[0]}..{part[-1]}: A {mean_a:.4f}  B {mean_b:.4f}  "
              f"A-B {m:+.4f} ± {1.96 * sd / math.sqrt(len(d)):.4f}")


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]) if len(sys.argv) == 4 else 0.0)
