#!/usr/bin/env bash
# Checks that third_party/candle-core is candle-core 0.11.1 as published on crates.io plus
# third_party/candle-core-0.11.1.patch and nothing else: the published archive (from cargo's
# cache when it is there, else from crates.io) is verified against its crates.io checksum and
# unpacked; every file but src/backprop.rs must be identical, and the diff of src/backprop.rs
# must be the committed patch. Needs only python3 and diffutils.
set -euo pipefail
cd "$(dirname "$0")/.."
NAME=candle-core-0.11.1
# The checksum crates.io publishes for this version (Cargo.lock's `checksum` before the patch).
SHA256=d11c8be87cfbaef9ebb62fb3f850d1fc8e00cc1d11d393fdbe55a4d5c2cdb325
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
python3 - "$NAME" "$SHA256" "$TMP" <<'PY'
import glob, hashlib, io, os, sys, tarfile, urllib.request
name, sha, tmp = sys.argv[1:]
home = os.environ.get("CARGO_HOME", os.path.expanduser("~/.cargo"))
cached = glob.glob(os.path.join(home, "registry", "cache", "*", name + ".crate"))
if cached:
    data = open(cached[0], "rb").read()
else:
    url = f"https://static.crates.io/crates/candle-core/{name}.crate"
    data = urllib.request.urlopen(url, timeout=60).read()
got = hashlib.sha256(data).hexdigest()
if got != sha:
    sys.exit(f"check-third-party: {name}.crate has sha256 {got}, crates.io publishes {sha}")
archive = tarfile.open(fileobj=io.BytesIO(data))
try:
    archive.extractall(tmp, filter="data")
except TypeError:  # Python < 3.11.4 has no filters; the checksum already pins the archive
    archive.extractall(tmp)
PY
UP=$TMP/$NAME
diff -r --exclude=target --exclude=backprop.rs "$UP" third_party/candle-core
diff -u "$UP/src/backprop.rs" third_party/candle-core/src/backprop.rs \
  | sed -e '1s|.*|--- a/src/backprop.rs|' -e '2s|.*|+++ b/src/backprop.rs|' > "$TMP/got.patch" || true
if ! cmp -s "$TMP/got.patch" third_party/candle-core-0.11.1.patch; then
  echo "check-third-party: src/backprop.rs differs from $NAME by more than the committed patch:" >&2
  diff "$TMP/got.patch" third_party/candle-core-0.11.1.patch >&2 || true
  exit 1
fi
echo "third_party/candle-core = $NAME (sha256 $SHA256) + third_party/candle-core-0.11.1.patch"
