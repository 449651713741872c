#!/usr/bin/env bash
# Set up pvbench from nothing: system GL libraries (EGL + OSMesa) when missing,
# a virtual environment in .venv, and the package with its dependencies
# (EXTRAS=all: with every extra, as `make test` installs it).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

need_pkgs=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libEGL.so.1 ' || need_pkgs+=(libegl1 libegl-mesa0)
have_lib 'libGL.so.1 ' || need_pkgs+=(libgl1)
have_lib 'libOSMesa.so' || need_pkgs+=(libosmesa6)
ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1 || need_pkgs+=(libgl1-mesa-dri)
if [ ${#need_pkgs[@]} -gt 0 ]; then
  echo "setup: installing system GL libraries: ${need_pkgs[*]}"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null && SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -qq || true
  $SUDO apt-get install -y -qq "${need_pkgs[@]}" >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV"
  "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# torch is pinned in pyproject.toml to the CPU wheel this machine carries.
# EXTRAS=all (make test) adds every optional part: the test tools, the optional engines.
target="."
[ -n "${EXTRAS:-}" ] && target=".[$EXTRAS]"
# setuptools prints an information-only note on every editable install of a
# package-dir layout ("be careful with folders ... same name as your
# package"); it is dropped here, every other message passes.
"$VENV/bin/python" -m pip install -q -e "$target" 2>&1 \
  | sed '/BuildBackendWarning: Editable installation\./,/with strategy, WheelFile/d' \
  | grep -v "is ignored: it is neither a file nor a directory" || true
"$VENV/bin/python" -c "import pvbench, torch, pyrender, mujoco, cv2, trimesh, pandas" \
  || { echo "setup: the installation is incomplete (see the pip output above)" >&2; exit 1; }
touch "$VENV/.installed"
echo "setup: ready ($("$VENV/bin/python" -c 'import torch; print("torch", torch.__version__)'))"
