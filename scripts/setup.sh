#!/usr/bin/env bash
# Installs what GeoGS's tests and demo need on a fresh Debian machine with Rust, once:
#   - a Vulkan driver (Mesa lavapipe) when the machine has none, for the wgpu kernels;
#   - Chromium and Node.js/npm when absent, for the browser viewer's tests (its bundle rebuilt
#     and compared; the page driven headless, WebGL through Chromium's SwiftShader);
#   - .venv with onnxruntime (the ONNX Runtime library `ort` loads), the reference
#     implementations the cross-check tests use (evo, scikit-image, plyfile, mcap, ...), and the
#     Python client (clients/python, editable) with grpcio-tools for its stubs.
# Safe to re-run: every step is skipped when already done.
set -euo pipefail
cd "$(dirname "$0")/.."

need_vulkan=1
for d in /usr/share/vulkan/icd.d /etc/vulkan/icd.d; do
  if compgen -G "$d/*.json" >/dev/null; then need_vulkan=0; fi
done
if [ "$need_vulkan" = 1 ] || ! ldconfig -p | grep -q libvulkan.so.1; then
  echo "setup: installing Mesa Vulkan drivers (lavapipe)"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
fi

# Debian's packages: the viewer's test drives the system Chromium (playwright downloads no
# browser). Without root or network the tests that need them skip, by name (CI fails them).
missing=()
command -v chromium >/dev/null || command -v chromium-browser >/dev/null || missing+=(chromium)
command -v node >/dev/null || missing+=(nodejs)
command -v npm >/dev/null || missing+=(npm)
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]} (the browser viewer's tests)"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  if ! { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null; }; then
    echo "setup: could not install ${missing[*]}: the viewer's tests will skip (CI fails them)" >&2
  fi
fi

stamp=.venv/.requirements-dev.txt
if [ ! -f "$stamp" ] || ! cmp -s requirements-dev.txt "$stamp"; then
  echo "setup: creating .venv (onnxruntime, evo, scikit-image, the Python client, ...)"
  if ! python3 -m venv .venv; then
    # Debian's system Python ships venv separately.
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq python3-venv >/dev/null
    rm -rf .venv
    python3 -m venv .venv
  fi
  .venv/bin/pip install -q --disable-pip-version-check --upgrade pip
  .venv/bin/pip install -q --disable-pip-version-check -r requirements-dev.txt
  cp requirements-dev.txt "$stamp"
fi
