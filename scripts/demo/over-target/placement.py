#!/usr/bin/env python3
"""How precisely a policy places its press, from `atvla eval sim` episodes: over the episodes
that ended over the red plate, the rms per axis (x, y pooled) and the median of the distance
between where the episode ended and the button, and the share within the success radius.
Usage: placement.py EVAL_DIR... (each holding episodes.jsonl)"""
import json
import math
import statistics
import sys

SUCCESS_RADIUS_PX = 16.0  # atvla_sim::scene::SUCCESS_RADIUS_PX (8.0 before commit 602969a)


def main(dirs):
    for d in dirs:
        with open(f"{d}/episodes.jsonl") as f:
            reached = [e for e in map(json.loads, f) if e["reached"]]
        if not reached:
            print(f"{d}: no episode reached the plate")
            continue
        err = [
            (e["final_offset_px"][0] - e["button_offset_px"][0],
             e["final_offset_px"][1] - e["button_offset_px"][1])
            for e in reached
        ]
        rms = math.sqrt(sum(x * x + y * y for x, y in err) / (2 * len(err)))
        r = [math.hypot(x, y) for x, y in err]
        inside = sum(v <= SUCCESS_RADIUS_PX for v in r) / len(r)
        print(f"{d}: {len(r)} reached, miss rms/axis {rms:.1f} px, median {statistics.median(r):.1f} px, "
              f"within {SUCCESS_RADIUS_PX:g} px {inside:.2f}")


if __name__ == "__main__":
    main(sys.argv[1:])
