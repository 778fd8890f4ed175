#!/usr/bin/env bash
# Set up (once) and run MOE-Care Tasks on a fresh Debian machine with Python 3.11.
#
#   ./moecare.sh run haircare     the haircare task on the simulated rig (any `moecare` command works)
#   ./moecare.sh test [ARGS]      the test suite (pytest ARGS; the default skips tests marked slow)
#
# MOECARE_EXTRAS (default "dev") names the optional extras to install, e.g. "dev,viz,cluster".
#
# Set-up: system libraries (libusb-1.0-0 for open3d, graphviz for tree pictures) when missing
# and we are root; a virtual environment in .venv; the CPU build of torch first (so pip never
# pulls a CUDA build), then this project with its dependencies. Re-runs only when
# pyproject.toml changes.
set -euo pipefail
cd "$(dirname "$0")"

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3
TORCH_PIN="torch==2.13.0"

system_packages() {
    local missing=()
    dpkg -s libusb-1.0-0 >/dev/null 2>&1 || missing+=(libusb-1.0-0)
    command -v dot >/dev/null 2>&1 || missing+=(graphviz)
    [ ${#missing[@]} -eq 0 ] && return
    if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
        echo "moecare.sh: installing ${missing[*]}" >&2
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
    else
        echo "moecare.sh: please install ${missing[*]} (sudo apt-get install ${missing[*]});" \
             "open3d needs libusb-1.0-0, tree pictures need graphviz" >&2
    fi
}

python_env() {
    local stamp=.venv/.installed extras=${MOECARE_EXTRAS:-dev}
    local want
    want="$(sha256sum pyproject.toml | cut -d' ' -f1) $extras"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
        return
    fi
    echo "moecare.sh: setting up .venv (first run takes a few minutes)" >&2
    [ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q "$TORCH_PIN"
    .venv/bin/python -m pip install -q -e ".[$extras]"
    echo "$want" > "$stamp"
}

system_packages
python_env

case "${1:-}" in
    test) shift; exec .venv/bin/python -m pytest "$@" ;;
    "") exec .venv/bin/moecare --help ;;
    *) exec .venv/bin/moecare "$@" ;;
esac
