#!/usr/bin/env bash
# Builds the browser viewer (viewer/) into the bundle `geogs serve --http` embeds and serves at
# /viewer: `npm ci` from the committed lockfile, then esbuild. The output is committed
# (viewer/dist), so a Rust build needs no Node; the viewer's tests rebuild it and compare.
#   scripts/build_viewer.sh [OUT_DIR]   (default viewer/dist)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="$(mkdir -p "${1:-$root/viewer/dist}" && cd "${1:-$root/viewer/dist}" && pwd)"
cd "$root/viewer"
npm ci --no-audit --no-fund --loglevel=error >/dev/null
npx --no-install esbuild src/main.js --bundle --format=esm --target=es2022 --minify \
  --legal-comments=none --log-level=warning --outfile="$out/viewer.js"
cp index.html viewer.css "$out/"
# What the bundle contains, with each package's licence text.
{
  echo "The viewer bundle (viewer.js) contains these npm packages:"
  for p in three @sparkjsdev/spark; do
    v=$(node -p "require('./node_modules/$p/package.json').version")
    l=$(node -p "require('./node_modules/$p/package.json').license")
    echo
    echo "== $p $v ($l)"
    echo
    cat "node_modules/$p/LICENSE"
  done
} > "$out/LICENSES.txt"
