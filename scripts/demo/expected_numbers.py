#!/usr/bin/env python3
"""The expected-numbers table of docs/demo.md ("Expected numbers"), by Monte Carlo from the task's
geometry alone (no model): the button uniform in a disc of BUTTON_SPREAD_PX around the plate's
centre, a press counted within SUCCESS_RADIUS_PX of it, presses placed with Gaussian error of
sigma px per axis around the plate's centre (blind) or around the button (sighted); the mean of
K = 4 blind samples has sigma / 2. Standard library only.

    python3 scripts/demo/expected_numbers.py            # the second sizes (28-px spread, 16-px radius)
    python3 scripts/demo/expected_numbers.py 14 8       # the first version's sizes
"""
import math
import random
import sys

spread, radius = (float(v) for v in (sys.argv[1:3] if len(sys.argv) > 2 else (28, 16)))
n = 400_000
rng = random.Random(0)


def button():
    r = spread * math.sqrt(rng.random())
    t = rng.random() * math.tau
    return r * math.cos(t), r * math.sin(t)


def rate(sigma, sighted):
    hits = 0
    for _ in range(n):
        bx, by = button()
        px, py = rng.gauss(0, sigma), rng.gauss(0, sigma)
        if sighted:
            bx, by = 0.0, 0.0
        hits += math.hypot(px - bx, py - by) <= radius
    return hits / n


print(f"spread {spread:g} px, success radius {radius:g} px, {n} draws per cell")
print("sigma  blind 1 sample  blind mean of 4  sighted")
for sigma in (0.0, 4.0, 6.0, 7.5, 8.0, 10.0):
    print(f"{sigma:5.1f}  {rate(sigma, False):14.3f}  {rate(sigma / 2, False):15.3f}  {rate(sigma, True):7.3f}")
