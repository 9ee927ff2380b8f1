#!/usr/bin/env bash
# Install the Node modules of the Foxglove client of the bridge tests (test/view_client.py):
# @foxglove/ws-protocol and ws, exactly as package-lock.json pins them, with `npm ci` into
# DIR/node_modules, outside the clone. Default DIR: $IMPACT_SIM_FOXGLOVE_CLIENT_DIR, else
# ${XDG_CACHE_HOME:-$HOME/.cache}/impact_sim_ros/foxglove-client (where the tests look).
# A no-op when DIR already holds the modules of this very lock file.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
dir=${1:-${IMPACT_SIM_FOXGLOVE_CLIENT_DIR:-${XDG_CACHE_HOME:-$HOME/.cache}/impact_sim_ros/foxglove-client}}

if ! command -v npm >/dev/null || ! command -v node >/dev/null; then
  echo "foxglove client: node and npm are needed (e.g. apt-get install nodejs npm)" >&2
  exit 1
fi
mkdir -p "$dir"
if [[ -f $dir/node_modules/.installed-lock.json ]] \
    && cmp -s "$here/package-lock.json" "$dir/node_modules/.installed-lock.json"; then
  echo "foxglove client: modules up to date in $dir/node_modules"
  exit 0
fi
cp "$here/package.json" "$here/package-lock.json" "$dir/"
(cd "$dir" && npm ci --no-audit --no-fund --loglevel=error)
cp "$here/package-lock.json" "$dir/node_modules/.installed-lock.json"
echo "foxglove client: installed $(cd "$dir" && node -p "require('@foxglove/ws-protocol/package.json').version" 2>/dev/null || echo '?') into $dir/node_modules"
