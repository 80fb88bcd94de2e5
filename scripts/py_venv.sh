#!/usr/bin/env bash
# `pip install ./py` into a fresh virtual environment (target/py-venv), as a user would, with the
# test and Ray extras; the Python package's tests run there. The venv is made once; the package is
# reinstalled every time so it matches the working tree.
#
# PDT_PY_PROFILE=dev (what `just test` sets) builds the extension with cargo's dev profile, so it
# reuses `cargo build --workspace`'s artifacts instead of a release build of burn; users get the
# release build.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/target/py-venv"
if [ ! -x "$venv/bin/python" ]; then
    echo "py: creating $venv" >&2
    python3 -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip
fi
if [ "${PDT_PY_PROFILE:-release}" != release ]; then
    export MATURIN_PEP517_ARGS="--profile ${PDT_PY_PROFILE} --strip"
fi
echo "py: pip install ./py[test,ray] into $venv (${PDT_PY_PROFILE:-release} profile)" >&2
# pip always rebuilds and reinstalls a local directory; the dependencies install once.
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "$root/py[test,ray]"
