"""The table of scripts/gpu/check.sh: reads what its steps left in OUT, writes OUT/gpu_check.json
and OUT/gpu_check.md and prints the Markdown. Standard library only (the GPU machine's python3
and a bare one here both run it).

    python3 scripts/gpu/summarize.py OUT DEVICE WALL_S
"""

import glob
import json
import math
import os
import statistics
import struct
import sys

# Bounds on the final actions' max |Δ| against LeRobot's (check.sh states why).
BOUNDS = {"f32": 1e-4, "bf16": 5e-2}


def read_safetensors(path, name):
    """One tensor of a safetensors file as a flat list of floats (F32 or BF16 only)."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        header = json.loads(f.read(n))
        meta = header[name]
        start, end = meta["data_offsets"]
        f.seek(8 + n + start)
        raw = f.read(end - start)
    if meta["dtype"] == "F32":
        return list(struct.unpack("<%df" % (len(raw) // 4), raw)), meta["shape"]
    if meta["dtype"] == "BF16":
        half = struct.unpack("<%dH" % (len(raw) // 2), raw)
        return [struct.unpack("<f", struct.pack("<I", h << 16))[0] for h in half], meta["shape"]
    raise ValueError(f"{path}:{name}: dtype {meta['dtype']}")


def load_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def last_json(path):
    """The JSON object a program printed last on stdout (after any text lines)."""
    try:
        text = open(path).read()
    except OSError:
        return None
    i = text.find("{")
    while i != -1:
        try:
            return json.loads(text[i:])
        except ValueError:
            i = text.find("\n{", i + 1)
            i = i + 1 if i != -1 else -1
    return None


def med(xs):
    return statistics.median(xs) if xs else None


def main():
    out, device, wall = sys.argv[1], sys.argv[2], float(sys.argv[3])
    steps = {}
    for line in open(os.path.join(out, "steps.jsonl")):
        s = json.loads(line)
        steps[s["step"]] = s
    res = {"device": device, "wall_s": wall, "steps": steps}
    gpu = os.path.join(out, "gpu.txt")
    res["gpu"] = open(gpu).read().strip() if os.path.exists(gpu) else None

    # 1. parity
    parity = []
    for rep in sorted(glob.glob(os.path.join(out, "parity_*_*.json"))):
        base = rep[: -len(".json")]
        fixture, dtype = os.path.basename(base)[len("parity_"):].rsplit("_", 1)
        row = {"fixture": fixture, "dtype": dtype, "bound": BOUNDS[dtype], "rc": steps.get(f"parity_{fixture}_{dtype}", {}).get("rc")}
        try:
            ours, shape = read_safetensors(base + ".safetensors", "actions")
            ref, rshape = read_safetensors(f"crates/atvla/tests/fixtures/pi0/{fixture}/golden.safetensors", "actions")
            if shape != rshape:
                raise ValueError(f"shape {shape} vs {rshape}")
            row["max_abs"] = max(abs(a - b) for a, b in zip(ours, ref))
            row["ok"] = row["max_abs"] <= row["bound"] and math.isfinite(row["max_abs"])
            r = load_json(rep) or {}
            row["s_per_call"] = med([x["total_s"] for x in r.get("runs", []) if "total_s" in x])
        except (OSError, ValueError, KeyError) as e:
            row["error"] = str(e)
            row["ok"] = False
        parity.append(row)
    res["parity"] = parity

    # 2. latency
    latency = []
    for cams in (1, 2):
        r = load_json(os.path.join(out, f"latency_cam{cams}.json"))
        if not r:
            latency.append({"cameras": cams, "error": f"no report (rc {steps.get(f'latency_cam{cams}', {}).get('rc')})"})
            continue
        v = {x["name"]: x for x in r["variants"]}
        names = list(v)
        tot = lambda n: med([t["total"] for t in v[n]["times"]])
        samp = lambda n: med([t["sampling"] for t in v[n]["times"]])
        latency.append({
            "cameras": cams, "preset": r["preset"], "prompt_tokens": r.get("prompt_tokens"),
            "max_token_len": r.get("max_token_len"), "action_horizon": r.get("action_horizon"),
            "num_steps": r.get("num_steps"), "dtype": r.get("dtype"),
            "pi0_s": tot(names[0]), "atvla_k4_quiet_s": tot(names[1]), "atvla_refine_s": tot(names[2]),
            "k4_over_one_chunk": tot(names[1]) / tot(names[0]),
            "k4_sampling_over_one": samp(names[1]) / samp(names[0]),
        })
    res["latency"] = latency

    # 3. training step
    t = last_json(os.path.join(out, "train_step.out"))
    mem = None
    csv = os.path.join(out, "train_mem.csv")
    if os.path.exists(csv):
        vals = [float(x) for x in open(csv).read().split() if x.replace(".", "", 1).isdigit()]
        mem = max(vals) * 2**20 if vals else None
    res["train"] = {"report": t, "peak_device_bytes": mem, "rc": steps.get("train_step", {}).get("rc")}

    # 4. LeRobot
    lr = last_json(os.path.join(out, "lerobot_latency.out"))
    res["lerobot"] = lr if lr else {"not_run": steps.get("lerobot_latency", {}).get("why", "failed, see lerobot_latency.log")}

    with open(os.path.join(out, "gpu_check.json"), "w") as f:
        json.dump(res, f, indent=1)
    md = render(res)
    with open(os.path.join(out, "gpu_check.md"), "w") as f:
        f.write(md)
    print(md)
    bad = [k for k, v in steps.items() if v["rc"] > 0] + [
        f"parity {p['fixture']} {p['dtype']}" for p in parity if not p["ok"]]
    if bad:
        print("gpu check: failed: " + ", ".join(bad), file=sys.stderr)
        sys.exit(1)


def fmt(x, unit="", nd=3):
    if x is None:
        return "–"
    if unit == "ms":
        return f"{1e3 * x:.1f} ms"
    if unit == "GiB":
        return f"{x / 2**30:.2f} GiB"
    return f"{x:.{nd}g}"


def render(r):
    dry = r["device"] == "cpu"
    lines = [f"# GPU check on {r['device']}" + (" (dry run: small shapes)" if dry else ""), ""]
    if r["gpu"]:
        lines += [f"Device: {r['gpu']}", ""]
    failed = [f"{k} (rc {v['rc']})" for k, v in r["steps"].items() if v["rc"] > 0]
    skipped = [k for k, v in r["steps"].items() if v["rc"] < 0]
    lines += [f"Wall time {r['wall_s']:.0f} s. Steps that failed: {', '.join(failed) or 'none'}; "
              f"skipped: {', '.join(skipped) or 'none'}.", ""]
    lines += ["## Golden parity (final actions against LeRobot 0.6.1)", "",
              "| fixture | dtype | max abs Δ | bound | within |", "|---|---|---:|---:|---|"]
    for p in r["parity"]:
        lines.append(f"| {p['fixture']} | {p['dtype']} | {fmt(p.get('max_abs'))} | {p['bound']:g} | "
                     f"{'yes' if p['ok'] else 'NO ' + p.get('error', '')} |")
    lines += ["", "## Latency at batch 1 (medians; eager launches)", "",
              "| views | preset | prompt tokens | H | steps | π0 | AtVLA K = 4, gate closed | ratio | AtVLA refining | K = 4 sampling / one |",
              "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for l in r["latency"]:
        if "error" in l:
            lines.append(f"| {l['cameras']} | {l['error']} | | | | | | | | |")
            continue
        lines.append(f"| {l['cameras']} | {l['preset']} | {l['prompt_tokens']} of {l['max_token_len']} | {l['action_horizon']} | "
                     f"{l['num_steps']} | {fmt(l['pi0_s'], 'ms')} | {fmt(l['atvla_k4_quiet_s'], 'ms')} | "
                     f"{l['k4_over_one_chunk']:.2f}× | {fmt(l['atvla_refine_s'], 'ms')} | {l['k4_sampling_over_one']:.2f}× |")
    t = r["train"]
    rep = t["report"] or {}
    lines += ["", "## One LoRA training step (batch 4, 1 view, bf16 base, rank 32, recomputation)", "",
              "| s / step | samples / s | trainable / total | peak device memory | peak host RSS |", "|---:|---:|---|---:|---:|"]
    if rep:
        lines.append(f"| {fmt(rep.get('s_per_step'))} | {fmt(rep.get('samples_per_s'))} | "
                     f"{rep.get('params_trainable')} / {rep.get('params_total')} | {fmt(t['peak_device_bytes'], 'GiB')} | "
                     f"{fmt(rep.get('peak_rss_bytes'), 'GiB')} |")
    else:
        lines.append(f"| failed (rc {t['rc']}), see train_step.log | | | | |")
    lines += ["", "## LeRobot's PyTorch on the same device", ""]
    lr = r["lerobot"]
    if "not_run" in lr:
        lines.append(f"Not run: {lr['not_run']}.")
    else:
        lines.append(f"`sample_actions`, {lr.get('cameras')} view(s), {lr.get('dtype')}: min {fmt(lr.get('min_s'), 'ms')}, "
                     f"peak device memory {fmt(lr.get('peak_device_bytes'), 'GiB')} (torch {lr.get('torch')}).")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
