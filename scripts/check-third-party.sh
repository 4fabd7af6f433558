#!/usr/bin/env bash
# Checks that third_party/candle-core is candle-core 0.11.1 as published on crates.io, without
# its examples/ (never built here), changed by third_party/candle-core-0.11.1.patch and nothing
# else: the published archive (from cargo's cache when it is there, else from crates.io) is
# verified against its crates.io checksum and unpacked, and the diff of the whole tree against
# it must be the committed patch. Needs only python3 and diffutils.
#
#   scripts/check-third-party.sh           # check
#   scripts/check-third-party.sh --write   # rewrite the patch from the copy (after changing it)
set -euo pipefail
cd "$(dirname "$0")/.."
NAME=candle-core-0.11.1
COPY=third_party/candle-core
PATCH=third_party/candle-core-0.11.1.patch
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
if [ -e "$COPY/examples" ]; then
  echo "check-third-party: $COPY/examples is not vendored (one writes a GPU trace to a fixed path)" >&2
  exit 1
fi
# The whole tree's diff with the paths made relative (a/…, b/…) and without timestamps.
(cd "$TMP" && diff -ruN --exclude=target --exclude=examples "$NAME" "$OLDPWD/$COPY") \
  | sed -E -e "s|^diff -ruN .*$NAME/([^ ]+) .*|diff -ruN a/\1 b/\1|" \
    -e "s|^--- $NAME/([^[:space:]]+).*|--- a/\1|" -e "s|^\+\+\+ .*/$COPY/([^[:space:]]+).*|+++ b/\1|" \
  > "$TMP/got.patch" || true
if [ "${1:-}" = --write ]; then
  cp "$TMP/got.patch" "$PATCH"
  echo "wrote $PATCH"
  exit 0
fi
if ! cmp -s "$TMP/got.patch" "$PATCH"; then
  echo "check-third-party: $COPY differs from $NAME by more than $PATCH:" >&2
  diff "$TMP/got.patch" "$PATCH" >&2 || true
  exit 1
fi
echo "$COPY = $NAME (sha256 $SHA256) without examples/, + $PATCH"
