#!/usr/bin/env python3
"""Two `atvla eval sim` runs on the same seeds compared episode by episode, as the report pairs
its rows (crates/atvla-eval/src/stats.rs): successes, discordant episodes, the paired difference
with its 95 % percentile-bootstrap interval (10 000 resamples) and the two-sided exact McNemar p;
then each run's share of fired calls made over the red plate (within 48 px of its centre).
For runs the report does not hold side by side (docs/demo.md, "50 000 crop updates").
Usage: paired.py EVAL_A EVAL_B (each holding episodes.jsonl)"""
import json
import math
import random
import sys

PLATE_RADIUS_PX = 48.0  # atvla_sim::scene::PLATE_RADIUS_PX


def load(d):
    with open(f"{d}/episodes.jsonl") as f:
        return {e["seed"]: e for e in map(json.loads, f)}


def mcnemar(b, c):
    n = b + c
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(min(b, c) + 1)) / 2**n)


def fired_over_plate(eps):
    fired = [c for e in eps for c in e["calls"] if c["fired"]]
    if not fired:
        return "-"
    return f"{sum(c['plate_distance_px'] <= PLATE_RADIUS_PX for c in fired) / len(fired):.2f}"


def main(a_dir, b_dir):
    a, b = load(a_dir), load(b_dir)
    seeds = sorted(set(a) & set(b))
    if len(seeds) != len(a) or len(seeds) != len(b):
        sys.exit(f"{a_dir} and {b_dir} hold different seeds")
    x = [int(a[s]["success"]) for s in seeds]
    y = [int(b[s]["success"]) for s in seeds]
    only_a = sum(i and not j for i, j in zip(x, y))
    only_b = sum(j and not i for i, j in zip(x, y))
    d = [i - j for i, j in zip(x, y)]
    rng = random.Random(17)
    boot = sorted(sum(rng.choice(d) for _ in d) / len(d) for _ in range(10_000))
    print(f"{a_dir} vs {b_dir}: n {len(seeds)}, successes {sum(x)} vs {sum(y)}, only first "
          f"{only_a}, only second {only_b}, difference {sum(d) / len(d):+.3f} "
          f"[{boot[249]:+.3f}, {boot[9749]:+.3f}], exact McNemar p {mcnemar(only_a, only_b):.2g}; "
          f"fired calls over the plate {fired_over_plate(a.values())} vs "
          f"{fired_over_plate(b.values())}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
