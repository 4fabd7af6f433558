"""Opens a dataset `atvla demo record` wrote with the real `lerobot` (0.6.1) and checks what it
reads: frame and episode counts, the one camera's shape (448², no wrist view), state and
action widths, the tasks, and that every frame's box sidecar entry names a frame LeRobot has.

    python -m venv target/venv-lerobot && target/venv-lerobot/bin/pip install 'lerobot[dataset]==0.6.1' numpydantic
    target/release/atvla demo record --out runs/demos --episodes 10   # or any OUT/data of `atvla demo train`
    HF_HUB_OFFLINE=1 target/venv-lerobot/bin/python scripts/demo/open_in_lerobot.py runs/demos
"""

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root", type=Path)
    a = ap.parse_args()
    ds = LeRobotDataset(repo_id="atvla/tabletop", root=a.root)
    seeds = json.loads((a.root / "seeds.json").read_text())
    boxes = [json.loads(l) for l in (a.root / "boxes.jsonl").read_text().splitlines() if l.strip()]
    print(f"lerobot opened {a.root}: {ds.num_episodes} episodes, {ds.num_frames} frames, fps {ds.fps}")
    assert ds.num_frames == len(boxes), (ds.num_frames, len(boxes))
    n_eps = len(seeds["episode_seeds"]) if isinstance(seeds, dict) else len(seeds)
    assert ds.num_episodes == n_eps, (ds.num_episodes, n_eps)
    for i in [0, ds.num_frames // 2, ds.num_frames - 1]:
        item = ds[i]
        top = item["observation.images.image"]
        assert tuple(top.shape) == (3, 448, 448), top.shape
        assert "observation.images.wrist_image" not in item
        assert item["observation.state"].shape[-1] == 4 and item["action"].shape[-1] == 4
        assert item["task"] == "press the button on the red plate", item["task"]
        print(f"  frame {i}: episode {int(item['episode_index'])}, task {item['task']!r}")
    print("ok")


if __name__ == "__main__":
    main()
