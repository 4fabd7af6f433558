"""How much of a fine-tune a bf16 export would round away.

Reads the base (bf16) and the export (the trained tensors in f32) of one `atvla train` run and
reports, over the tensors the run changed, the norm of bf16(W) - W against the norm of the update
W - W_base, and the share of changed elements that bf16 rounds back to the base value.
Numpy only (the safetensors layout is read by hand): scripts/bench/export_rounding.sh runs it.
"""
import json, struct, sys
import numpy as np

def read(path):
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    h = json.loads(b[8:8 + n])
    data = b[8 + n:]
    out = {}
    for k, v in h.items():
        if k == "__metadata__":
            continue
        s, e = v["data_offsets"]
        raw = np.frombuffer(data[s:e], dtype={"F32": "<f4", "BF16": "<u2", "F64": "<f8"}[v["dtype"]])
        if v["dtype"] == "BF16":
            raw = (raw.astype(np.uint32) << 16).view(np.float32)
        out[k] = (v["dtype"], raw.astype(np.float64).reshape(v["shape"]))
    return out

def bf16(x):
    u = x.astype(np.float32).view(np.uint32).astype(np.uint64)
    r = ((u + 0x7FFF + ((u >> 16) & 1)) >> 16) << 16  # round to nearest even
    return r.astype(np.uint32).view(np.float32).astype(np.float64)

base, exp = read(sys.argv[1]), read(sys.argv[2])
d2 = l2 = 0.0
erased = total = 0
rows = []
for k, (dt, w) in exp.items():
    if dt != "F32" or base[k][0] != "BF16" or k.endswith("lm_head.weight"):
        continue
    w0 = base[k][1]
    delta = w - w0
    if not np.any(delta):
        continue
    r = bf16(w)
    lost = r - w
    d2 += float((delta ** 2).sum()); l2 += float((lost ** 2).sum())
    moved = delta != 0
    erased += int((r[moved] == w0[moved]).sum()); total += int(moved.sum())
    rows.append((k, float(np.linalg.norm(lost) / np.linalg.norm(delta))))
print(json.dumps({
    "tensors": len(rows),
    "rounding_error_over_update_norm": (l2 / d2) ** 0.5,
    "moved_elements_rounded_back_to_base": erased / max(total, 1),
    "moved_elements": total,
    "worst": sorted(rows, key=lambda r: -r[1])[:3],
}, indent=1))
