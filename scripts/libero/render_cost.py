#!/usr/bin/env python3
"""What the camera resolution costs per LIBERO step: env.step time (physics + the agentview and wrist
renders) and the bytes of the openpi request. One resolution per process: two offscreen envs in one
process corrupt each other's renders (blank or noise frames, timed as fast). Alternate runs so that
machine load hits every resolution alike:

    for r in 256 512 256 512; do
        MUJOCO_GL=egl .venv-libero/bin/python scripts/libero/render_cost.py --resolution $r --steps 30
    done
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from openpi_client import msgpack_numpy  # noqa: E402

DUMMY = [0.0] * 6 + [-1.0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--steps", type=int, default=30, help="timed steps per resolution")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps first (numba JIT, caches)")
    ap.add_argument("--suite", default="libero_spatial")
    ap.add_argument("--task", type=int, default=0)
    args = ap.parse_args()

    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    suite = benchmark.get_benchmark_dict()[args.suite]()
    task = suite.get_task(args.task)
    init = suite.get_task_init_states(args.task)[0]
    bddl = pathlib.Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
    r = args.resolution
    env = OffScreenRenderEnv(bddl_file_name=str(bddl), camera_heights=r, camera_widths=r)
    env.seed(7)
    env.reset()
    env.set_init_state(init)
    for _ in range(args.warmup):
        env.step(DUMMY)
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        obs, *_ = env.step(DUMMY)
        times.append((time.perf_counter() - t) * 1000)
    img = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
    wrist = np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1])
    request = {
        "observation/image": img,
        "observation/wrist_image": wrist,
        "observation/state": np.zeros(8),
        "prompt": str(task.language),
    }
    out = {
        "resolution": r,
        "step_ms_median": statistics.median(times),
        "step_ms_min": min(times),
        "request_bytes": len(msgpack_numpy.packb(request)),
        # A blank render would time nothing: report the pixels' spread.
        "agentview_std": float(img.std()),
        "wrist_std": float(wrist.std()),
    }
    print(json.dumps(out))
    env.close()


if __name__ == "__main__":
    main()
