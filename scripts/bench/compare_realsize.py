"""Summarise scripts/bench/pi0_realsize.sh: times (best of N), ratio, peak memory, action agreement,
a per-phase table, and the GEMM path atvla logged (`gemm: …`, from `nn::gemm::path`)."""
import json
import sys
from pathlib import Path

from safetensors.numpy import load_file

out = Path(sys.argv[1])
rows = []
for dt in sys.argv[2:]:
    lr = json.loads((out / f"lerobot_{dt}.json").read_text())
    at = json.loads((out / f"atvla_{dt}.json").read_text())
    lr_best = min(lr["per_call_s"])
    at_runs = [r["total_s"] for r in at["runs"]]
    at_best = min(at_runs)
    best = min(at["runs"], key=lambda r: r["total_s"])
    la = load_file(str(out / f"lerobot_actions_{dt}.safetensors"))["actions"]
    aa = load_file(str(out / f"atvla_actions_{dt}.safetensors"))["actions"]
    diff = float(abs(la - aa).max())
    rows.append((dt, lr_best, at_best, lr["peak_rss_bytes"], at["peak_rss_bytes"], diff, best, lr))
print(f"{'dtype':6} {'LeRobot s':>10} {'atvla s':>9} {'LeRobot/atvla':>14} {'LeRobot peak GiB':>17} {'atvla peak GiB':>15} {'max|Δa|':>9}")
for dt, l, a, lp, ap, d, _, _ in rows:
    print(f"{dt:6} {l:10.2f} {a:9.2f} {l / a:14.2f} {lp / 2**30:17.2f} {ap / 2**30:15.2f} {d:9.2e}")
print()
print(f"{'phase (best run)':18} " + " ".join(f"{'LeRobot ' + dt:>13} {'atvla ' + dt:>11}" for dt, *_ in rows))
phases = [("vision", "vision_s", lambda c: c["vision_s"]),
          ("prefill", "prefill_s", lambda c: c["prefill_s"]),
          ("sampling (10 st.)", "sampling_s", lambda c: sum(c["denoise_steps_s"])),
          ("total", "total_s", lambda c: c["total_s"])]
for name, key, lr_of in phases:
    cells = []
    for dt, _, _, _, _, _, best, lr in rows:
        c = min(lr["calls"], key=lambda c: c["total_s"])
        cells.append(f"{lr_of(c):13.2f} {best[key]:11.2f}")
    print(f"{name:18} " + " ".join(cells))
print()
for dt, *_ in rows:
    log = (out / f"atvla_{dt}.log").read_text(errors="replace")
    path = next((ln.split("gemm: ", 1)[1].strip() for ln in log.splitlines() if "gemm: " in ln), "not logged")
    print(f"{dt}: atvla GEMM path: {path}")
