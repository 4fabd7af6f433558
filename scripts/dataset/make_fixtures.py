"""Writes the `atvla-dataset` test fixtures with the real `lerobot==0.6.1`, offline, and exports
what `LeRobotDataset.__getitem__` returns for them so the Rust tests need no Python or torch.

    python -m venv target/venv-lerobot && target/venv-lerobot/bin/pip install 'lerobot[dataset]==0.6.1' numpydantic
    HF_HUB_OFFLINE=1 target/venv-lerobot/bin/python scripts/dataset/make_fixtures.py \
        --out crates/atvla-dataset/tests/fixtures --openpi-normalize PATH/TO/openpi/src/openpi/shared/normalize.py

Datasets (3 episodes of 12/7/16 frames, 2 tasks, fps 10, cameras 32x40 and 24x36, state 8, action 7):
  v30_images/  v3.0, PNG frames in parquet     (LeRobotDataset.create(use_videos=False))
  v30_video/   v3.0, AV1 MP4 video (PyAV)      (LeRobotDataset.create(use_videos=True))
  v21_images/  v2.1, made from v30_images with pyarrow (lerobot >= 0.4 cannot write v2.1); the
               expected samples are v30_images's, and this script checks that lerobot's own
               v2.1 -> v3.0 converter turns it back into a dataset that reads identically.
  v21_video/   v2.1 with one AV1 mp4 per episode and camera, made from v30_video (frames decoded
               and re-encoded with PyAV's libsvtav1, LeRobot's encoder settings); its expected samples
               are what LeRobotDataset returns for lerobot's own v2.1 -> v3.0 conversion of it (the
               converter concatenates the episode files by stream copy, so the frames are the same).
  written_by_atvla/  v30_images rewritten by atvla-dataset's writer (`cargo run -p atvla-dataset
               --example rewrite`); LeRobotDataset opens it unchanged and this script checks that its
               samples equal v30_images's; its expected.safetensors is what LeRobotDataset returns.
Each gets `expected.safetensors`: for the probed indices (episode starts, middles, ends) the
tensors `{i}/<key>` as `__getitem__` returns them with PI0's delta_timestamps (action chunk of 50),
images as u8 HWC; the task strings are in the metadata (`{i}/task`). `v30_images` also gets
`expected_norm_stats.json`, computed by openpi's own `RunningStats` over the same samples in index
order (as `scripts/compute_norm_stats.py` does, one sample per batch).
"""

import argparse
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
import torch
from safetensors.numpy import save_file

from lerobot.datasets.lerobot_dataset import LeRobotDataset

FPS = 10
HORIZON = 50
LENGTHS = [12, 7, 16]
TASKS = ["pick up the red block", "open the top drawer", "pick up the red block"]
CAMERAS = {"observation.images.image": (32, 40), "observation.images.wrist_image": (24, 36)}


def features(video: bool) -> dict:
    f = {
        k: {"dtype": "video" if video else "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        for k, (h, w) in CAMERAS.items()
    }
    f["observation.state"] = {"dtype": "float32", "shape": (8,), "names": [f"s{i}" for i in range(8)]}
    f["action"] = {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]}
    return f


def frame_image(ep: int, t: int, h: int, w: int) -> np.ndarray:
    # Smooth gradients plus a moving square: compressible, and every frame differs.
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(x * 255 // max(w - 1, 1)), (y * 255 // max(h - 1, 1)), np.full_like(x, 40 * ep + 5 * t)], -1)
    cy, cx = (3 + 2 * t) % (h - 6), (5 + 3 * t + 7 * ep) % (w - 6)
    img[cy : cy + 6, cx : cx + 6] = [250, 30 + 20 * ep, 200 - 10 * t % 200]
    return img.astype(np.uint8)


def write_lerobot(root: Path, video: bool) -> None:
    if root.exists():
        shutil.rmtree(root)
    ds = LeRobotDataset.create(
        repo_id=f"atvla/{root.name}", fps=FPS, features=features(video), root=root, robot_type="fixture", use_videos=video
    )
    rng = np.random.default_rng(0)
    for ep, n in enumerate(LENGTHS):
        for t in range(n):
            frame = {k: frame_image(ep, t, h, w) for k, (h, w) in CAMERAS.items()}
            frame["observation.state"] = (rng.normal(size=8) + 0.1 * t).astype(np.float32)
            frame["action"] = (rng.normal(size=7) * (1 + ep) + t).astype(np.float32)
            frame["task"] = TASKS[ep]
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


def probe_indices(ds: LeRobotDataset) -> list[int]:
    out = []
    for ep in ds.meta.episodes:
        a, b = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
        out += [a, a + 1, (a + b) // 2, b - 2, b - 1]
    return sorted(set(out))


def export_samples(root: Path, out_name: str = "expected.safetensors", source: Path | None = None) -> dict:
    """Dumps `__getitem__` of the probed indices of the dataset at `source` (default `root`)."""
    src = source or root
    ds = LeRobotDataset(f"atvla/{src.name}", root=src, delta_timestamps={"action": [i / FPS for i in range(HORIZON)]})
    tensors, meta = {}, {"horizon": str(HORIZON)}
    idx = probe_indices(ds)
    meta["indices"] = json.dumps(idx)
    for i in idx:
        item = ds[i]
        for k, v in item.items():
            if k == "task":
                meta[f"{i}/task"] = v
            elif k in CAMERAS:
                # float CHW in [0, 1] -> u8 HWC; exact for k/255 values.
                tensors[f"{i}/{k}"] = np.ascontiguousarray((v.permute(1, 2, 0) * 255).round().to(torch.uint8).numpy())
            elif isinstance(v, torch.Tensor):
                a = v.numpy()
                tensors[f"{i}/{k}"] = a.astype(np.uint8) if a.dtype == np.bool_ else np.ascontiguousarray(a.reshape(-1) if a.ndim == 0 else a)
    save_file(tensors, str(root / out_name), metadata=meta)
    return {"indices": idx}


def reencode_episode_videos(src: Path, dst: Path, info: dict) -> None:
    """Per-episode mp4 files (v2.1 layout) from a v3.0 dataset's shared ones, pts 0..n-1 at 1/fps."""
    from fractions import Fraction

    import av
    import pyarrow.parquet as pq

    fps = info["fps"]
    episodes = pq.read_table(src / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    for key, ft in info["features"].items():
        if ft["dtype"] != "video":
            continue
        for ep in episodes:
            e = ep["episode_index"]
            a, b = ep[f"videos/{key}/from_timestamp"], ep[f"videos/{key}/to_timestamp"]
            shared = src / f"videos/{key}/chunk-{ep[f'videos/{key}/chunk_index']:03d}/file-{ep[f'videos/{key}/file_index']:03d}.mp4"
            with av.open(str(shared)) as c:
                frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0) if a - 1e-4 <= f.time < b - 1e-4]
            assert len(frames) == ep["length"], (key, e, len(frames))
            out = dst / f"videos/chunk-000/{key}/episode_{e:06d}.mp4"
            out.parent.mkdir(parents=True, exist_ok=True)
            with av.open(str(out), "w") as c:
                s = c.add_stream("libsvtav1", rate=fps, options={"g": "2", "crf": "30", "preset": "12"})
                s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
                s.time_base = Fraction(1, fps)
                for i, f in enumerate(frames):
                    vf = av.VideoFrame.from_ndarray(f, format="rgb24")
                    vf.pts, vf.time_base = i, Fraction(1, fps)
                    for pkt in s.encode(vf):
                        c.mux(pkt)
                for pkt in s.encode():
                    c.mux(pkt)


def write_v21(src: Path, dst: Path) -> None:
    """Splits a v3.0 dataset into the v2.1 layout (per-episode parquet and mp4, jsonl metadata)."""
    import pyarrow.parquet as pq

    if dst.exists():
        shutil.rmtree(dst)
    info = json.loads((src / "meta/info.json").read_text())
    table = pq.read_table(src / "data/chunk-000/file-000.parquet")
    tasks = pq.read_table(src / "meta/tasks.parquet").to_pandas()
    task_of = {int(r.task_index): name for name, r in tasks.iterrows()}
    (dst / "meta").mkdir(parents=True)
    (dst / "data/chunk-000").mkdir(parents=True)
    ep_col = table.column("episode_index").to_numpy()
    episodes, stats_lines = [], []
    for ep in sorted(set(ep_col.tolist())):
        part = table.filter(ep_col == ep)
        pq.write_table(part, dst / f"data/chunk-000/episode_{ep:06d}.parquet")
        tasks_ep = sorted({task_of[int(t)] for t in part.column("task_index").to_numpy()})
        episodes.append({"episode_index": ep, "tasks": tasks_ep, "length": part.num_rows})
        stats_lines.append({"episode_index": ep, "stats": {}})
    with open(dst / "meta/episodes.jsonl", "w") as f:
        f.writelines(json.dumps(e) + "\n" for e in episodes)
    with open(dst / "meta/tasks.jsonl", "w") as f:
        f.writelines(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in sorted(task_of.items()))
    # Per-episode stats as v2.1 writes them (no quantiles), taken from the v3 episodes table.
    epi = pq.read_table(src / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    with open(dst / "meta/episodes_stats.jsonl", "w") as f:
        for row in epi:
            st = {}
            for k in info["features"]:
                if f"stats/{k}/mean" in row:
                    st[k] = {s: row[f"stats/{k}/{s}"] for s in ("min", "max", "mean", "std", "count")}
            f.write(json.dumps({"episode_index": row["episode_index"], "stats": st}) + "\n")
    v21 = {
        "codebase_version": "v2.1",
        "robot_type": info["robot_type"],
        "total_episodes": info["total_episodes"],
        "total_frames": info["total_frames"],
        "total_tasks": info["total_tasks"],
        "total_videos": 0,
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": info["fps"],
        "splits": info["splits"],
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": None,
        "features": {k: {kk: vv for kk, vv in v.items() if kk != "fps"} for k, v in info["features"].items()},
    }
    n_videos = sum(1 for v in info["features"].values() if v["dtype"] == "video")
    if n_videos:
        v21["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        v21["total_videos"] = n_videos * info["total_episodes"]
        reencode_episode_videos(src, dst, info)
    (dst / "meta/info.json").write_text(json.dumps(v21, indent=4))


def check_v21_converts(v21: Path, work: Path) -> Path:
    """Runs lerobot's own v2.1 -> v3.0 converter on a copy of the fixture; returns the copy."""
    conv = work / f"{v21.name}_converted"
    if conv.exists():
        shutil.rmtree(conv)
    shutil.copytree(v21, conv)
    cmd = [sys.executable, "-m", "lerobot.scripts.convert_dataset_v21_to_v30", f"--repo-id=atvla/{conv.name}",
           f"--root={conv}", "--push-to-hub=false"]
    subprocess.run(cmd, check=True, capture_output=True)
    return conv


def openpi_norm_stats(root: Path, normalize_py: Path) -> dict:
    spec = importlib.util.spec_from_file_location("openpi_normalize", normalize_py)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ds = LeRobotDataset(f"atvla/{root.name}", root=root, delta_timestamps={"action": [i / FPS for i in range(HORIZON)]})
    stats = {"state": mod.RunningStats(), "actions": mod.RunningStats()}
    for i in range(len(ds)):
        item = ds[i]
        for key, src in (("state", "observation.state"), ("actions", "action")):
            v = item[src].numpy()
            stats[key].update(v.reshape(-1, v.shape[-1]))
    out = {}
    for k, s in stats.items():
        ns = s.get_statistics()
        out[k] = {f: [float(x) for x in np.asarray(getattr(ns, f))] for f in ("mean", "std", "q01", "q99")}
    return {"norm_stats": out}


def v21_video(out: Path, work: Path) -> None:
    write_v21(out / "v30_video", out / "v21_video")
    conv = check_v21_converts(out / "v21_video", work)
    export_samples(conv)
    shutil.copy(conv / "expected.safetensors", out / "v21_video/expected.safetensors")
    print("v21_video: expected samples from LeRobotDataset on lerobot's conversion of it")


def check_written(out: Path) -> None:
    """Our writer's dataset, read by LeRobotDataset, gives the samples of the dataset it copied."""
    src, dst = out / "v30_images", out / "written_by_atvla"
    if dst.exists():
        shutil.rmtree(dst)
    subprocess.run(["cargo", "run", "-q", "-p", "atvla-dataset", "--example", "rewrite", "--", str(src), str(dst)], check=True)
    export_samples(dst)
    from safetensors.numpy import load_file

    x, y = load_file(str(dst / "expected.safetensors")), load_file(str(src / "expected.safetensors"))
    assert x.keys() == y.keys(), set(x.keys()) ^ set(y.keys())
    bad = [k for k in x if not np.array_equal(x[k], y[k])]
    assert not bad, f"LeRobotDataset reads our written dataset differently: {bad[:5]}"
    ours = json.loads((dst / "meta/stats.json").read_text())
    theirs = json.loads((src / "meta/stats.json").read_text())
    worst = max(
        float(np.max(np.abs(np.asarray(ours[k][s], dtype=np.float64) - np.asarray(theirs[k][s], dtype=np.float64))))
        for k in theirs for s in theirs[k]
    )
    print(f"written_by_atvla: LeRobotDataset reads it to the same samples; stats.json max abs diff {worst:.3g}")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--openpi-normalize", type=Path, required=True, help="openpi's src/openpi/shared/normalize.py")
    p.add_argument("--work", type=Path, default=Path("target/fixture-work"))
    p.add_argument("--written-only", action="store_true", help="only redo written_by_atvla")
    p.add_argument("--v21-video-only", action="store_true", help="only redo v21_video")
    a = p.parse_args()
    if a.written_only:
        check_written(a.out)
        return
    if a.v21_video_only:
        v21_video(a.out, a.work)
        return
    a.out.mkdir(parents=True, exist_ok=True)
    a.work.mkdir(parents=True, exist_ok=True)
    write_lerobot(a.out / "v30_images", video=False)
    export_samples(a.out / "v30_images")
    write_lerobot(a.out / "v30_video", video=True)
    export_samples(a.out / "v30_video")
    write_v21(a.out / "v30_images", a.out / "v21_images")
    shutil.copy(a.out / "v30_images/expected.safetensors", a.out / "v21_images/expected.safetensors")
    conv = check_v21_converts(a.out / "v21_images", a.work)
    export_samples(conv)
    from safetensors.numpy import load_file

    x, y = load_file(str(conv / "expected.safetensors")), load_file(str(a.out / "v30_images/expected.safetensors"))
    assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x), "v2.1 -> v3.0 conversion reads differently"
    print("v21_images: lerobot's converter output reads identically to v30_images")
    v21_video(a.out, a.work)
    ns = openpi_norm_stats(a.out / "v30_images", a.openpi_normalize)
    (a.out / "v30_images/expected_norm_stats.json").write_text(json.dumps(ns, indent=2))
    check_written(a.out)
    print("fixtures written to", a.out)


if __name__ == "__main__":
    main()
