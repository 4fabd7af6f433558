"""Summarise scripts/bench/pi0_realsize.sh: times (best of N), ratio, peak memory, action agreement."""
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
for dt, _, _, _, _, _, best, lr in rows:
    c = min(lr["calls"], key=lambda c: c["total_s"])
    print(f"{dt}: atvla vision {best['vision_s']:.2f} / prefill {best['prefill_s']:.2f} / sampling {best['sampling_s']:.2f} s;"
          f" LeRobot vision {c['vision_s']:.2f} / prefill {c['prefill_s']:.2f}"
          f" / sampling {sum(c['denoise_steps_s']):.2f} s")
