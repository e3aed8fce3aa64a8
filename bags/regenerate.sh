#!/bin/sh
# Regenerate the sample bags bit for bit (from the repository root: sh bags/regenerate.sh).
# The bags depend only on these configs and seeds (log times are the data's stamps), so the
# sha256 sums in bags/SHA256SUMS must match afterwards: sh bags/regenerate.sh --check
set -e
cd "$(dirname "$0")/.."
RS_BAG="${RS_BAG:-.venv/bin/rs-bag}"
export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:-$PWD/.venv}"
for name in example1 example2 damage; do
    "$RS_BAG" record sim "bags/$name" --config "bags/$name.yaml" --overwrite
done
if [ "$1" = "--check" ]; then
    sha256sum -c bags/SHA256SUMS
else
    sha256sum bags/example1/* bags/example2/* bags/damage/* > bags/SHA256SUMS
fi
