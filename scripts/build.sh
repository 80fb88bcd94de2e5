#!/usr/bin/env bash
# The one debug build every recipe shares (`just demo`, `just test`, `just faults`, `just fuzz`):
# the whole workspace with its tests. Another package set (`cargo build -p pdt-cli`) makes cargo
# unify other features, and burn and its neighbours compile again; this way they compile once.
# A first build says what it is doing before it starts, and shows cargo's progress.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x target/debug/pdt ]; then
    echo "build: compiling pdt and its dependencies (burn, mujoco-rs, hdf5, mcap, pyo3) once, with cargo's progress below: about 17 minutes on two cores; later builds take seconds" >&2
fi
cargo build --workspace --all-targets
