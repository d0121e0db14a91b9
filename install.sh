#!/bin/sh
# Install augbot from this checkout into ./.venv, with what it needs from the system.
#   ./install.sh            development install: augbot, the test tools, and Mosquitto (tests use it)
#   ./install.sh --runtime  what a robot needs to run augbot, nothing more
# Works on Debian 12+, Ubuntu 22.04+ and Raspberry Pi OS (bookworm); uses sudo when not root.
set -eu
cd "$(dirname "$0")"

runtime=false
[ "${1:-}" = "--runtime" ] && runtime=true

as_root() { if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi; }

missing=""
python3 -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null \
    || { echo "install.sh: augbot needs Python >= 3.11 as python3" >&2; exit 1; }
python3 -c 'import ensurepip, venv' 2>/dev/null || missing="$missing python3-venv"
on_pi=false
grep -qs "Raspberry Pi" /proc/device-tree/model && on_pi=true
# gpiozero's pin library on the Pi comes from Raspberry Pi OS (python3-lgpio), not from PyPI
if [ "$on_pi" = true ] && ! python3 -c 'import lgpio' 2>/dev/null; then
    missing="$missing python3-lgpio"
fi
# a C compiler and Python's headers build the EKF's compiled hot path and least squares' solver
# (optional: without them augbot runs the same arithmetic in Python, to the same bits, slower)
command -v cc >/dev/null 2>&1 || missing="$missing gcc libc6-dev"
python3 -c 'import os, sys, sysconfig
sys.exit(not os.path.exists(os.path.join(sysconfig.get_paths()["include"], "Python.h")))' \
    2>/dev/null || missing="$missing python3-dev"
if [ "$runtime" = false ] && ! command -v mosquitto >/dev/null 2>&1 \
        && [ ! -x /usr/sbin/mosquitto ]; then
    missing="$missing mosquitto"
fi
if [ -n "$missing" ]; then
    echo "install.sh: installing system packages:$missing"
    as_root apt-get update -q
    # shellcheck disable=SC2086 # word splitting of the package list is wanted
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q $missing
fi

venv_flags=""
[ "$on_pi" = true ] && venv_flags="--system-site-packages"  # to see python3-lgpio
# shellcheck disable=SC2086 # an empty flag list is wanted
[ -x .venv/bin/python ] || python3 -m venv $venv_flags .venv
# uv (from PyPI, a wheel only: never built here) installs the same packages as pip, compiled to
# bytecode as pip does them, in a fraction of the time: the development install 42 s against
# 2 min on this 2-core machine, measured 2026-12-18; where it has no wheel (a 32-bit Pi Zero's
# armv6), pip does the work
if .venv/bin/python -m pip install -q --only-binary=:all: uv >/dev/null 2>&1; then
    pip_install() { .venv/bin/uv pip install -q --compile-bytecode --python .venv/bin/python "$@"; }
else
    .venv/bin/python -m pip install -q --upgrade pip
    pip_install() { .venv/bin/python -m pip install -q "$@"; }
fi
if [ "$runtime" = true ]; then
    pip_install '.[live]'
    .venv/bin/python -m pip uninstall -q -y uv >/dev/null 2>&1 || true  # not the robot's
else
    pip_install -e '.[dev]'
    # augbot's own modules compiled to bytecode, as pip compiles what it installs (an editable
    # install points at this checkout, which it leaves alone): where PYTHONDONTWRITEBYTECODE is
    # set, as on many containers and CI machines, nothing else caches them, and every process
    # of the suite would compile each module it imports anew (a third of a second of CPU each)
    .venv/bin/python -m compileall -q -j 0 augbot >/dev/null
fi
# -P: the installed augbot, not this checkout's sources (which a --runtime install leaves as
# they are, without the compiled parts it built into .venv)
built="$(.venv/bin/python -P -c 'from augbot.estimators.kalman import compiled
from augbot.geometry import multilateration
print(compiled.KERNEL + multilateration.solver())')"
if [ "$built" = cc ]; then
    echo "install.sh: the EKF's compiled hot path and least squares' compiled solver are built"
else
    echo "install.sh: the EKF's compiled hot path or least squares' compiled solver did not build" \
        "(no C compiler or Python headers?); augbot runs the same arithmetic in Python, slower" >&2
fi
echo "install.sh: done; the augbot command is .venv/bin/augbot"
