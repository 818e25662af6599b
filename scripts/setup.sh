#!/usr/bin/env bash
# One-time (idempotent) setup of what cargo cannot fetch: the MuJoCo shared library from
# the official PyPI wheel, the Mesa EGL libraries for headless rendering, and Prometheus and
# Chromium for the dashboards tests.
# Nothing is downloaded from anywhere but PyPI and Debian's package archive.
# `--runtime`: only what the g2a binary needs to run (MuJoCo and EGL), not the test suite's
# tools (a container image's, deploy/Containerfile).
set -euo pipefail
runtime_only=false
case "${1:-}" in
  --runtime) runtime_only=true ;;
  "") ;;
  *) printf 'setup: error: unknown argument %s (use --runtime or nothing)\n' "$1" >&2; exit 2 ;;
esac

MUJOCO_VERSION="3.17.0"
say() { printf 'setup: %s\n' "$*"; }
fail() { printf 'setup: error: %s\n' "$*" >&2; exit 1; }
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# Where MuJoCo goes: the folder above `$MUJOCO_DYNAMIC_LINK_DIR` where that is set (the
# Makefile sets one outside the clone, shared by every clone), else third_party/mujoco,
# where .cargo/config.toml points a plain `cargo` by default.
in_clone="$root/third_party/mujoco"
if [ -n "${MUJOCO_DYNAMIC_LINK_DIR:-}" ]; then
  [ "$(basename "$MUJOCO_DYNAMIC_LINK_DIR")" = lib ] \
    || fail "MUJOCO_DYNAMIC_LINK_DIR must name a folder called lib (it is $MUJOCO_DYNAMIC_LINK_DIR)"
  dest="$(dirname "$MUJOCO_DYNAMIC_LINK_DIR")"
else
  dest="$in_clone"
fi
lib="$dest/lib"


# --- MuJoCo ---------------------------------------------------------------------------
if [ -f "$lib/libmujoco.so.$MUJOCO_VERSION" ] && [ -L "$lib/libmujoco.so" ] \
   && [ -f "$dest/include/mujoco/mujoco.h" ]; then
  say "MuJoCo $MUJOCO_VERSION already in $lib"
else
  command -v python3 >/dev/null || fail "python3 is needed to fetch the MuJoCo wheel from PyPI; install python3 and pip"
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  say "downloading the mujoco==$MUJOCO_VERSION wheel from PyPI (no dependencies)"
  python3 -m pip download --quiet --no-deps --only-binary=:all: "mujoco==$MUJOCO_VERSION" -d "$tmp" \
    || fail "pip could not download mujoco==$MUJOCO_VERSION; check that PyPI is reachable"
  wheel="$(ls "$tmp"/mujoco-"$MUJOCO_VERSION"-*.whl 2>/dev/null | head -n 1)"
  [ -n "$wheel" ] || fail "no mujoco wheel for this platform was downloaded into $tmp"
  say "extracting libmujoco and headers from $(basename "$wheel")"
  python3 - "$wheel" "$tmp/x" <<'PY'
import sys, zipfile
wheel, out = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    names = [n for n in z.namelist() if n.startswith("mujoco/libmujoco.so") or n.startswith("mujoco/include/")]
    if not names:
        sys.exit("the wheel has no mujoco/libmujoco.so")
    for n in names:
        z.extract(n, out)
PY
  partial="$dest.partial.$$"   # this run's own, since clones share the folder
  rm -rf "$partial"
  mkdir -p "$partial/lib"
  cp "$tmp/x/mujoco/libmujoco.so.$MUJOCO_VERSION" "$partial/lib/" \
    || fail "the wheel did not contain libmujoco.so.$MUJOCO_VERSION"
  ln -sf "libmujoco.so.$MUJOCO_VERSION" "$partial/lib/libmujoco.so"
  cp -r "$tmp/x/mujoco/include" "$partial/include"
  rm -rf "$dest"
  mv -T "$partial" "$dest"   # the folder appears complete or not at all
  say "MuJoCo $MUJOCO_VERSION installed in $lib"
fi
# A plain `cargo` in this clone (.cargo/config.toml's third_party/mujoco) finds the same files.
if [ "$dest" != "$in_clone" ] && [ ! -e "$in_clone" ]; then
  mkdir -p "$(dirname "$in_clone")"
  ln -s "$dest" "$in_clone"
  say "linked $in_clone to $dest"
fi

# --- EGL (headless OpenGL through Mesa) -----------------------------------------------
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
if have_lib 'libEGL.so.1' && have_lib 'libEGL_mesa.so.0' && [ -d /usr/lib/x86_64-linux-gnu/dri ] ; then
  say "EGL (Mesa) present"
else
  pkgs="libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1"
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "installing $pkgs from Debian"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $pkgs >/dev/null \
      || fail "apt-get could not install $pkgs"
  else
    fail "headless rendering needs Mesa's EGL; run: sudo apt-get install $pkgs"
  fi
fi

if $runtime_only; then
  say "done (runtime only)"
  exit 0
fi

# --- Prometheus and Chromium (the dashboards tests run a real server and a real browser) --
# Debian's packages; no service is left running (the tests start their own on free ports).
need_tool() { # command package why
  if command -v "$1" >/dev/null; then
    say "$1 present"
  elif [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "installing $2 from Debian ($3)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$2" >/dev/null \
      || fail "apt-get could not install $2"
    (command -v systemctl >/dev/null && systemctl stop "$2" 2>/dev/null) || true
  else
    fail "$3 needs $1; run: sudo apt-get install $2"
  fi
}
need_tool prometheus prometheus "the Prometheus test in tests/dashboards.rs"
need_tool chromium chromium "the browser test of the web dashboard in tests/web_dashboard.rs"
need_tool openssl openssl "the certificates of the TLS test in tests/tls.rs"
need_tool ip iproute2 "the hosts (network namespaces) of tests/multihost.rs and tests/nemesis.rs"

# --- OpenBLAS (the tuned sgemm that `g2a bench train` measures training against) -------
if have_lib 'libopenblas.so.0'; then
  say "OpenBLAS present"
elif [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  say "installing libopenblas0-pthread from Debian (the sgemm yardstick of g2a bench train)"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends libopenblas0-pthread >/dev/null \
    || fail "apt-get could not install libopenblas0-pthread"
else
  fail "the sgemm yardstick of g2a bench train needs OpenBLAS; run: sudo apt-get install libopenblas0-pthread"
fi

say "done"
