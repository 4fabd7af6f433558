#!/usr/bin/env python3
"""Evaluate a policy server on LIBERO, headless, with the same client loop as openpi's LIBERO example.

The per-step behaviour follows openpi's `examples/libero/main.py`: renders rotated 180°, state =
eef_pos ‖ axis-angle(eef_quat) ‖ gripper_qpos (float64 [8]), 10 settle steps of `[0]*6 + [-1]`, a new
chunk every 5 steps (first 5 rows), suite step limits spatial 220 / object 280 / goal 300 /
libero_10 520 / libero_90 400, `np.random.seed(7)` and `env.seed(7)`, `done` = success.

One deliberate difference: the images are sent at the simulator's native resolution (`--resolution`,
default 256 = openpi's LIBERO_ENV_RESOLUTION), never resized on the client. openpi's example shrinks
them to 224 with `image_tools.resize_with_pad`; the server resizes to the model's 224 itself, and
AtVLA's refinement cuts its crop from the full-resolution frame (see scripts/libero/README.md).

Additions for CI and analysis (none change what the policy sees):
- waits for the server's /healthz first (openpi-client 0.1.2 does not retry a refused connection);
- task and episode selection; `--max-replans` ends an episode after that many policy calls (smoke runs);
- one JSON per episode (success, steps, per-phase timing, server timings, diagnostics summary) and a
  per-task success table (also written as summary.json);
- optional MP4 (10 fps, as openpi) of the native agentview and wrist frames side by side, with the
  AtVLA crop box drawn on the camera it was cut from (reply `box_camera`) on the frames whose action
  chunk came from a reply where refinement fired;
- per policy call: request bytes and the reply's `fired` / `refined` / `box`;
- after a connection error the next episode reconnects (openpi's loop would fail every later episode).

    MUJOCO_GL=egl python scripts/libero/eval.py --port 8000 --suite libero_spatial --tasks 0 --episodes 1
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import os
import pathlib
import sys
import time
import urllib.request

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from openpi_client import msgpack_numpy  # noqa: E402
from openpi_client import websocket_client_policy  # noqa: E402

LIBERO_DUMMY_ACTION = [0.0] * 6 + [-1.0]
# openpi examples/libero/main.py: LIBERO_ENV_RESOLUTION = 256 (camera height and width).
LIBERO_ENV_RESOLUTION = 256
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}

log = logging.getLogger("libero-eval")


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """robosuite's transform_utils.quat2axisangle (xyzw), as openpi's example uses it."""
    quat = np.array(quat, dtype=np.float64)
    quat[3] = min(max(quat[3], -1.0), 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def wait_for_server(host: str, port: int, timeout_s: float) -> None:
    url = f"http://{host}:{port}/healthz"
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        if time.monotonic() > deadline:
            raise SystemExit(f"server at {url} not healthy after {timeout_s:.0f} s")
        time.sleep(0.5)


def parse_ids(spec: str, n: int) -> list[int]:
    """'all', '3', '0,2,5' or '2-4' (inclusive)."""
    if spec == "all":
        return list(range(n))
    ids: list[int] = []
    for part in spec.split(","):
        if "-" in part:
            a, b = part.split("-")
            ids.extend(range(int(a), int(b) + 1))
        else:
            ids.append(int(part))
    for i in ids:
        if not 0 <= i < n:
            raise SystemExit(f"id {i} out of range 0..{n - 1}")
    return ids


def lookup(reply: dict, dotted: str):
    cur = reply
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return None
        cur = cur[part]
    return cur


def reply_box(reply: dict, fired_key: str, box_key: str):
    """The crop box of a reply whose refinement fired, as [x0, y0, x1, y1] or None."""
    fired = lookup(reply, fired_key)
    box = lookup(reply, box_key)
    if not fired or box is None:
        return None
    box = [float(v) for v in np.asarray(box).reshape(-1)[:4]]
    return box if len(box) == 4 else None


def draw_box(frame: np.ndarray, box, color=(255, 40, 40), width: int = 2) -> np.ndarray:
    """Draws [x0, y0, x1, y1], fractions of the frame's width and height, on a copy."""
    h, w = frame.shape[:2]
    x0, y0, x1, y1 = box
    x0, x1, y0, y1 = x0 * w, x1 * w, y0 * h, y1 * h
    x0, x1 = sorted((int(round(x0)), int(round(x1))))
    y0, y1 = sorted((int(round(y0)), int(round(y1))))
    x0, x1 = max(0, x0), min(w - 1, x1)
    y0, y1 = max(0, y0), min(h - 1, y1)
    out = frame.copy()
    if x1 <= x0 or y1 <= y0:
        return out
    out[y0 : y0 + width, x0 : x1 + 1] = color
    out[max(y0, y1 - width + 1) : y1 + 1, x0 : x1 + 1] = color
    out[y0 : y1 + 1, x0 : x0 + width] = color
    out[y0 : y1 + 1, max(x0, x1 - width + 1) : x1 + 1] = color
    return out


def video_frame(cams: tuple[np.ndarray, np.ndarray], box) -> np.ndarray:
    """Agentview | wrist at native resolution, the crop box drawn on the camera it was cut from."""
    cams = list(cams)
    if box is not None:
        b, camera = box
        if 0 <= camera < len(cams):
            cams[camera] = draw_box(cams[camera], b)
    return np.concatenate(cams, axis=1)


class Client:
    """openpi-client with reconnect-on-demand."""

    def __init__(self, args):
        self.args = args
        self.policy = None
        self.metadata = None

    def get(self):
        if self.policy is None:
            self.policy = websocket_client_policy.WebsocketClientPolicy(
                self.args.host, self.args.port, api_key=self.args.api_key
            )
            self.metadata = self.policy.get_server_metadata()
            log.info("connected; server metadata %s", self.metadata)
        return self.policy

    def drop(self):
        self.policy = None


def run_episode(args, env, task_description: str, init_state, client: Client, max_steps: int) -> dict:
    rec: dict = {
        "success": False,
        "steps": 0,
        "policy_calls": 0,
        "capped": False,
        "error": None,
        "fired_calls": 0,
        "refined_calls": 0,
        "calls": [],
        "resolution": args.resolution,
        "timing_s": collections.defaultdict(float),
        "rtt_ms": [],
        "env_step_ms": [],
        "server_infer_ms": [],
        "policy_infer_ms": [],
    }
    frames: list[tuple[np.ndarray, np.ndarray]] = []
    boxes: list = []
    t0 = time.monotonic()
    env.reset()
    rec["timing_s"]["reset"] += time.monotonic() - t0
    t0 = time.monotonic()
    obs = env.set_init_state(init_state)
    rec["timing_s"]["set_init_state"] += time.monotonic() - t0
    action_plan: collections.deque = collections.deque()
    current_box = None
    t = 0
    done = False
    while t < max_steps + args.num_steps_wait:
        try:
            if t < args.num_steps_wait:
                t1 = time.monotonic()
                obs, _reward, done, _info = env.step(LIBERO_DUMMY_ACTION)
                rec["timing_s"]["env_step"] += time.monotonic() - t1
                t += 1
                continue

            t1 = time.monotonic()
            # openpi's 180° rotation (the renders are upside down); no resize: the native pixels go out.
            img = np.ascontiguousarray(obs["agentview_image"][::-1, ::-1])
            wrist = np.ascontiguousarray(obs["robot0_eye_in_hand_image"][::-1, ::-1])
            rec["timing_s"]["preprocess"] += time.monotonic() - t1
            if args.video:
                frames.append((img, wrist))
                boxes.append(current_box)

            if not action_plan:
                if args.max_replans is not None and rec["policy_calls"] >= args.max_replans:
                    rec["capped"] = True
                    break
                element = {
                    "observation/image": img,
                    "observation/wrist_image": wrist,
                    "observation/state": np.concatenate(
                        (obs["robot0_eef_pos"], quat2axisangle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"])
                    ),
                    "prompt": str(task_description),
                }
                if not rec["calls"]:
                    # Once per episode: what one request weighs on the wire (openpi's own encoding).
                    rec["request_bytes"] = len(msgpack_numpy.packb(element))
                t1 = time.monotonic()
                reply = client.get().infer(element)
                rtt = time.monotonic() - t1
                rec["timing_s"]["policy"] += rtt
                rec["rtt_ms"].append(rtt * 1000)
                rec["policy_calls"] += 1
                st = reply.get("server_timing") or {}
                pt = reply.get("policy_timing") or {}
                if "infer_ms" in st:
                    rec["server_infer_ms"].append(float(st["infer_ms"]))
                if "infer_ms" in pt:
                    rec["policy_infer_ms"].append(float(pt["infer_ms"]))
                fired = bool(lookup(reply, args.fired_key))
                refined = bool(lookup(reply, "refined"))
                box = reply_box(reply, args.fired_key, args.box_key)
                camera = lookup(reply, "box_camera")
                camera = int(camera) if camera is not None else 0
                rec["calls"].append({"fired": fired, "refined": refined, "box": box, "box_camera": camera})
                rec["fired_calls"] += int(fired)
                rec["refined_calls"] += int(refined)
                current_box = (box, camera) if box is not None else None
                if args.video and boxes:
                    boxes[-1] = current_box
                chunk = reply["actions"]
                assert len(chunk) >= args.replan_steps, (
                    f"replanning every {args.replan_steps} steps needs that many actions, got {len(chunk)}"
                )
                action_plan.extend(chunk[: args.replan_steps])

            action = action_plan.popleft()
            t1 = time.monotonic()
            obs, _reward, done, _info = env.step(action.tolist())
            dt = time.monotonic() - t1
            rec["timing_s"]["env_step"] += dt
            # Physics plus the two renders: what the resolution costs per step.
            rec["env_step_ms"].append(dt * 1000)
            if done:
                rec["success"] = True
                break
            t += 1
        except Exception as e:  # noqa: BLE001 - openpi's loop logs and ends the episode the same way
            log.error("episode error: %s: %s", type(e).__name__, e)
            rec["error"] = f"{type(e).__name__}: {e}"
            client.drop()
            break
    rec["steps"] = t
    rec["timing_s"] = dict(rec["timing_s"])
    rec["_frames"] = (frames, boxes)
    return rec


def summarise(values: list[float]) -> dict | None:
    if not values:
        return None
    a = np.asarray(values)
    return {"n": len(a), "mean": float(a.mean()), "p50": float(np.percentile(a, 50)), "max": float(a.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--api-key", default=None)
    ap.add_argument("--suite", default="libero_spatial", choices=sorted(MAX_STEPS))
    ap.add_argument("--tasks", default="all", help="'all', '3', '0,2,5' or '2-4'")
    ap.add_argument("--episodes", type=int, default=50, help="episodes per task")
    ap.add_argument("--episode-start", type=int, default=0, help="first init-state index")
    ap.add_argument("--max-replans", type=int, default=None, help="end an episode after this many policy calls")
    ap.add_argument("--max-steps", type=int, default=None, help="override the suite's step limit")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument(
        "--resolution",
        type=int,
        default=LIBERO_ENV_RESOLUTION,
        help="camera height and width of the render, sent as is (openpi's LIBERO example renders 256)",
    )
    ap.add_argument("--replan-steps", type=int, default=5)
    ap.add_argument("--num-steps-wait", type=int, default=10)
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("libero-out"))
    ap.add_argument("--video", action="store_true", help="write one MP4 per episode (needs imageio[ffmpeg])")
    ap.add_argument("--fired-key", default="fired", help="reply key (dotted path) saying refinement fired")
    ap.add_argument("--box-key", default="box", help="reply key (dotted path) of the crop box [x0, y0, x1, y1]")
    ap.add_argument("--healthz-timeout", type=float, default=600.0)
    ap.add_argument(
        "--strict", action="store_true", help="exit 1 if any episode ended on an exception (for CI smoke runs)"
    )
    ap.add_argument(
        "--expect-refined",
        action="store_true",
        help="exit 1 unless every policy call reports fired and refined with a box (a server run with --tau 0)",
    )
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

    from libero.libero import benchmark, get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    np.random.seed(args.seed)
    suite = benchmark.get_benchmark_dict()[args.suite]()
    task_ids = parse_ids(args.tasks, suite.n_tasks)
    max_steps = args.max_steps or MAX_STEPS[args.suite]
    args.out.mkdir(parents=True, exist_ok=True)
    if args.video:
        import imageio  # noqa: F401 - fail early, before hours of simulation

    log.info("waiting for http://%s:%d/healthz", args.host, args.port)
    wait_for_server(args.host, args.port, args.healthz_timeout)
    client = Client(args)
    client.get()

    table: dict[int, dict] = {}
    errors = 0
    not_refined = 0
    total_calls = 0
    run_t0 = time.monotonic()
    for task_id in task_ids:
        task = suite.get_task(task_id)
        init_states = suite.get_task_init_states(task_id)
        episodes = range(args.episode_start, min(args.episode_start + args.episodes, len(init_states)))
        t0 = time.monotonic()
        bddl = pathlib.Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
        env = OffScreenRenderEnv(
            bddl_file_name=str(bddl), camera_heights=args.resolution, camera_widths=args.resolution
        )
        env.seed(args.seed)
        env_create_s = time.monotonic() - t0
        row = {"task": task.language, "episodes": 0, "successes": 0}
        for ep in episodes:
            log.info("task %d (%s) episode %d", task_id, task.language, ep)
            t0 = time.monotonic()
            rec = run_episode(args, env, task.language, init_states[ep], client, max_steps)
            frames, boxes = rec.pop("_frames")
            rec.update(
                suite=args.suite,
                task_id=task_id,
                task=task.language,
                episode=ep,
                seed=args.seed,
                max_steps=max_steps,
                wall_s=time.monotonic() - t0,
                env_create_s=env_create_s if ep == episodes.start else 0.0,
                rtt_ms=summarise(rec["rtt_ms"]),
                env_step_ms=summarise(rec["env_step_ms"]),
                server_infer_ms=summarise(rec["server_infer_ms"]),
                policy_infer_ms=summarise(rec["policy_infer_ms"]),
            )
            stem = f"{args.suite}_task{task_id:02d}_ep{ep:02d}"
            if args.video and frames:
                import imageio

                suffix = "success" if rec["success"] else "failure"
                video = args.out / f"{stem}_{suffix}.mp4"
                imageio.mimwrite(video, [video_frame(f, b) for f, b in zip(frames, boxes)], fps=10)
                rec["video"] = str(video)
            (args.out / f"{stem}.json").write_text(json.dumps(rec, indent=2))
            row["episodes"] += 1
            row["successes"] += int(rec["success"])
            errors += int(rec["error"] is not None)
            total_calls += rec["policy_calls"]
            not_refined += sum(1 for c in rec["calls"] if not (c["fired"] and c["refined"] and c["box"]))
            log.info(
                "  success=%s steps=%d calls=%d fired=%d refined=%d capped=%s wall=%.1fs request=%s bytes",
                rec["success"], rec["steps"], rec["policy_calls"], rec["fired_calls"], rec["refined_calls"],
                rec["capped"], rec["wall_s"], rec.get("request_bytes"),
            )
        env.close()
        table[task_id] = row

    total_e = sum(r["episodes"] for r in table.values())
    total_s = sum(r["successes"] for r in table.values())
    print(f"\n{args.suite}: per-task success")
    print(f"{'task':>4}  {'succ':>4}/{'eps':<4} {'rate':>6}  description")
    for tid, r in table.items():
        rate = r["successes"] / r["episodes"] if r["episodes"] else 0.0
        print(f"{tid:>4}  {r['successes']:>4}/{r['episodes']:<4} {rate:>6.1%}  {r['task']}")
    print(f"total {total_s}/{total_e} = {total_s / max(total_e, 1):.1%} in {time.monotonic() - run_t0:.0f} s")
    summary = {
        "suite": args.suite,
        "episodes": total_e,
        "successes": total_s,
        "success_rate": total_s / max(total_e, 1),
        "tasks": table,
        "server_metadata": client.metadata,
        "args": {k: str(v) if isinstance(v, pathlib.Path) else v for k, v in vars(args).items()},
    }
    summary["episodes_with_errors"] = errors
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    if errors:
        print(f"{errors} episode(s) ended on an exception (see the per-episode JSON)")
    if not_refined:
        print(f"{not_refined} policy call(s) did not report fired + refined + box")
    if args.expect_refined and not total_calls:
        print("--expect-refined: no policy call was made")
        not_refined += 1
    return 1 if (errors and args.strict) or (not_refined and args.expect_refined) else 0


if __name__ == "__main__":
    sys.exit(main())
