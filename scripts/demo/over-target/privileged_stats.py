"""norm_stats.json for the privileged-state control: the base model's statistics (so the
paired `pi0` run and this one normalise actions and the effector's state alike), with the two
privileged state dims (the button's offset) taken from the demonstrations' own statistics
(`atvla dataset stats --format openpi DATA`, per frame)."""
import json
import sys

base_path, data_stats_path, out_path = sys.argv[1:4]
base = json.load(open(base_path))["norm_stats"]
data = json.load(open(data_stats_path))["norm_stats"]["state"]
state = base["state"]
if len(state["mean"]) != 4 or len(data["mean"]) != 6:
    sys.exit(f"expected a 4-dim base state and 6-dim data state, got {len(state['mean'])} and {len(data['mean'])}")
for k in ("mean", "std", "q01", "q99"):
    state[k] = state[k] + data[k][4:6]
json.dump({"norm_stats": base}, open(out_path, "w"), indent=1)
print("privileged dims: mean", data["mean"][4:6], "std", data["std"][4:6])
