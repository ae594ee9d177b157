#!/usr/bin/env bash
# Create (or reuse) .venv with Python 3.12 and install mmds with its locked dependencies.
# Idempotent: a stamp of requirements.lock + pyproject.toml skips work that is already done.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
VENV=${MMDS_VENV:-.venv}

is312() { [ -x "$1" ] && "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; }

find_python() {
  local c
  for c in "${MMDS_PYTHON:-}" "$(command -v python3.12 || true)" "$(command -v python3 || true)"; do
    if [ -n "$c" ] && is312 "$c"; then echo "$c"; return; fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    for c in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.|$)' | sort -V -r); do
      c="$(pyenv root)/versions/$c/bin/python3.12"
      if is312 "$c"; then echo "$c"; return; fi
    done
  fi
  for c in "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do
    if is312 "$c"; then echo "$c"; return; fi
  done
  return 1
}

# Headless MuJoCo rendering needs EGL + Mesa; install them when missing and we are root on Debian.
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "bootstrap: installing EGL/Mesa for headless rendering" >&2
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1 libgl1-mesa-dri >/dev/null
  else
    echo "bootstrap: libEGL.so.1 not found: install your distribution's libegl1 and Mesa drivers" >&2
  fi
fi

# torchcodec (LeRobotDataset's default video backend, lerobot-info) loads FFmpeg's shared libraries;
# on Debian 12 FFmpeg 5.1's make torchcodec 0.11 load. mmds itself decodes with PyAV and needs none.
FFMPEG_LIBS="libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8"
if ! ldconfig -p 2>/dev/null | grep -q 'libavdevice.so.59'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && grep -q 'VERSION_ID="12"' /etc/os-release 2>/dev/null; then
    echo "bootstrap: installing FFmpeg 5.1 libraries for torchcodec" >&2
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $FFMPEG_LIBS >/dev/null; } ||
      echo "bootstrap: could not install $FFMPEG_LIBS: read datasets with LeRobotDataset(..., video_backend=\"pyav\") (see docs/datasets.md)" >&2
  else
    echo "bootstrap: FFmpeg's libavdevice.so.59 not found: torchcodec will not load; install FFmpeg 5.1's libraries, or read datasets with video_backend=\"pyav\" (see docs/datasets.md)" >&2
  fi
fi

if ! is312 "$VENV/bin/python"; then
  PY=$(find_python) || { echo "bootstrap: Python 3.12 not found: install it (e.g. 'pyenv install 3.12') or set MMDS_PYTHON" >&2; exit 1; }
  echo "bootstrap: creating $VENV with $PY" >&2
  rm -rf "$VENV"
  "$PY" -m venv "$VENV"
fi

STAMP="$VENV/.mmds-stamp"
WANT=$(cat requirements.lock pyproject.toml | sha256sum | cut -d' ' -f1)
if [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ] || ! "$VENV/bin/python" -c 'import mmds' 2>/dev/null; then
  echo "bootstrap: installing dependencies into $VENV (first time: a few minutes, torch is large)" >&2
  [ -x "$VENV/bin/uv" ] || "$VENV/bin/python" -m pip install -q --disable-pip-version-check "uv==0.13.15"
  # --compile-bytecode: uv writes no .pyc by default, so with PYTHONDONTWRITEBYTECODE set (containers, CI)
  # or read-only site-packages every process would compile torch and lerobot from source (seconds each).
  "$VENV/bin/uv" pip install -q --compile-bytecode --python "$VENV/bin/python" -r requirements.lock
  "$VENV/bin/uv" pip install -q --python "$VENV/bin/python" --no-deps -e .
  echo "$WANT" > "$STAMP"
fi
# mmds' own bytecode (checked by mtime, so a no-op when up to date): test subprocesses then skip compiling it.
"$VENV/bin/python" -m compileall -q src >/dev/null || true
