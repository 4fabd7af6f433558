"""Loader throughput, side by side in one run: atvla-dataset's Loader against LeRobotDataset +
torch DataLoader on the same fixture, the same thread count and the same PI0 samples (an action
chunk of 50 with action_is_pad, every camera decoded), shuffled.

    target/venv-lerobot/bin/python scripts/dataset/bench_loader.py \
        [--dataset crates/atvla-dataset/tests/fixtures/v30_video] [--workers 2] [--samples 400]

Both clocks start at the first sample (worker start-up excluded) and stop at the last.
Results go to stdout as a table and to bench-out/dataset-loader.json.
"""

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def lerobot(root: Path, workers: int, samples: int, horizon: int) -> dict:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    torch.set_num_threads(1)
    ds = LeRobotDataset(f"atvla/{root.name}", root=root, delta_timestamps={"action": [i / 10 for i in range(horizon)]})
    g = torch.Generator().manual_seed(0)
    sampler = torch.utils.data.RandomSampler(ds, replacement=True, num_samples=samples, generator=g)
    dl = torch.utils.data.DataLoader(ds, batch_size=None, sampler=sampler, num_workers=workers, prefetch_factor=4 if workers else None)
    it = iter(dl)
    next(it)
    t = time.perf_counter()
    n = 0
    for _ in it:
        n += 1
    dt = time.perf_counter() - t
    return {"impl": "lerobot 0.6.1 + torch DataLoader", "workers": workers, "samples": n, "seconds": dt, "samples_per_s": n / dt}


def ours(root: Path, workers: int, samples: int, horizon: int) -> dict:
    cmd = ["cargo", "run", "-q", "--release", "-p", "atvla-dataset", "--example", "bench_loader", "--",
           str(root), str(workers), str(samples), str(horizon)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1]
    return json.loads(out)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--dataset", type=Path, default=Path("crates/atvla-dataset/tests/fixtures/v30_video"))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--samples", type=int, default=400)
    p.add_argument("--horizon", type=int, default=50)
    a = p.parse_args()
    rows = [ours(a.dataset, a.workers, a.samples, a.horizon), lerobot(a.dataset, a.workers, a.samples, a.horizon)]
    print(f"dataset {a.dataset}  workers {a.workers}  samples {a.samples}  horizon {a.horizon}")
    print(f"{'loader':<36} {'samples/s':>10} {'seconds':>8}")
    for r in rows:
        print(f"{r['impl']:<36} {r['samples_per_s']:>10.1f} {r['seconds']:>8.2f}")
    Path("bench-out").mkdir(exist_ok=True)
    Path("bench-out/dataset-loader.json").write_text(json.dumps({"dataset": str(a.dataset), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
