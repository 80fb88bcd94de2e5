# pdt: `just demo` and `just test` are all a newcomer needs (README.md).

set shell := ["bash", "-euo", "pipefail", "-c"]

root := justfile_directory()
python := root / ".venv/bin/python"

# mujoco-rs links against the wheel's libmujoco (SPEC.md §3); `setup` makes this directory.
export MUJOCO_DYNAMIC_LINK_DIR := root / ".venv/mujoco-link"
# The Python end-to-end tests drive this binary.
export PDT_BIN := root / "target/debug/pdt"
pdt := root / "target/debug/pdt"

# List the recipes.
default:
    @just --list

# Create .venv with the pinned Python packages and the libmujoco link directory (idempotent).
setup:
    @scripts/setup.sh

# Run the main job on the shipped hopper pool (datasets/): export it to D4RL HDF5 and convert it
# back, pre-train reward-free, fine-tune on 10 labelled trajectories (with the RTG head, and
# without it: the paper's ablation), train the Decision Transformer on the same 10, evaluate all
# three in MuJoCo (PDT with RTGs from its head, the other two aiming at the best return of the 10
# labelled trajectories, the only returns they saw), and print the comparison.
demo: setup
    @scripts/build.sh
    mkdir -p out/demo
    {{pdt}} export datasets/hopper-medium-replay -o out/demo/pdt-hopper-medium-replay.hdf5 --force
    {{pdt}} convert out/demo/pdt-hopper-medium-replay.hdf5 -o out/demo/hopper-mr --force
    {{pdt}} pretrain --data out/demo/hopper-mr --steps 1500 --config configs/demo.toml --out out/demo/pre.mpk --force
    {{pdt}} finetune --checkpoint out/demo/pre.mpk --data out/demo/hopper-mr --trajectories 10 --steps 800 --config configs/demo.toml --out out/demo/ft.mpk --force
    {{pdt}} finetune --checkpoint out/demo/pre.mpk --data out/demo/hopper-mr --trajectories 10 --steps 800 --config configs/demo.toml --no-rtg-head --out out/demo/ft-no-rtg.mpk --force
    {{pdt}} train dt --data out/demo/hopper-mr --trajectories 10 --steps 800 --config configs/demo.toml --out out/demo/dt.mpk --force
    {{pdt}} eval --checkpoint out/demo/ft.mpk --episodes 10 --json > out/demo/eval-pdt.json
    {{pdt}} eval --checkpoint out/demo/ft-no-rtg.mpk --episodes 10 --json > out/demo/eval-no-rtg.json
    {{pdt}} eval --checkpoint out/demo/dt.mpk --episodes 10 --json > out/demo/eval-dt.json
    {{python}} scripts/demo_table.py "PDT (pre-train + 10 traj.)=out/demo/eval-pdt.json" "PDT w/o RTG head=out/demo/eval-no-rtg.json" "DT (10 traj.)=out/demo/eval-dt.json"

# Every test: Rust unit and integration tests, the end-to-end tests of the binary, then the
# Python package: `pip install ./py` into a fresh venv (target/py-venv) and its tests there.
test: setup
    @scripts/build.sh
    cargo test --workspace
    {{python}} -m pytest tests/py tests/faults -q -m "not wgpu"
    scripts/fuzz.sh 20
    PDT_PY_PROFILE=dev scripts/py_venv.sh
    target/py-venv/bin/python -m pytest py/tests -q

# The GPU path (docs/DEVICES.md): a second build, with the wgpu device, into target/wgpu (about
# 40 minutes on two cores, once), then pre-training and fine-tuning on this machine's Vulkan
# device against the CPU, step by step (lavapipe, Mesa's Vulkan on the CPU, where there is no GPU:
# `setup` installs it), and the CLI on both devices.
test-wgpu: setup
    #!/usr/bin/env bash
    set -euo pipefail
    export CARGO_TARGET_DIR={{root}}/target/wgpu
    features=pdt-cli/wgpu,pdt-train/wgpu
    cargo build --workspace --all-targets --features "$features"
    cargo test --workspace --features "$features" --test devices -- --nocapture
    PDT_BIN={{root}}/target/wgpu/debug/pdt {{python}} -m pytest tests/py/test_wgpu.py -q -m wgpu

# The fault-injection suite in its long form: every long command SIGKILLed at 50 seeded moments
# (tests/faults/; `just test` runs it with 3), its tally in out/faults.jsonl.
faults points="50": setup
    @scripts/build.sh
    mkdir -p out && rm -f out/faults.jsonl
    FAULTS_POINTS={{points}} FAULTS_REPORT={{root}}/out/faults.jsonl {{python}} -m pytest tests/faults -q
    cat out/faults.jsonl

# Fuzz every reader (D4RL and Minari input, shards, manifests, checkpoints, config and experiment
# TOML, recorded episodes) for SECONDS each; a failing input stays in fuzz/crashes/.
fuzz seconds="60": setup
    scripts/fuzz.sh {{seconds}}

# Install the Python package (`import pdt`) into .venv, release build, as `pip install ./py` does.
py-install: setup
    {{python}} -m pip install --disable-pip-version-check "./py[gym]"

# Build the wheel users and Ray nodes install (dist/pdt_py-VERSION-cp39-abi3-manylinux_*.whl,
# checked by auditwheel) and install it into a fresh venv to prove it works.
wheel:
    @scripts/wheel.sh

# Benchmarks against the Python references (`just bench convert`, `train`, `eval`, `cql`),
# `just bench equivalence`: pdt's DT and CQL against independent PyTorch references,
# `just bench kitchen`: FrankaKitchen's step against gymnasium-robotics', `just bench fsync`:
# what durable outputs cost, and `just bench vec`: pdt.make_vec against gymnasium's
# SyncVectorEnv (on the release build of pdt-py, installed into target/bench-venv); not tests.
bench what="convert": setup
    #!/usr/bin/env bash
    set -euo pipefail
    if [ "{{what}}" = vec ]; then
        [ -x target/bench-venv/bin/python ] || python3 -m venv target/bench-venv
        target/bench-venv/bin/python -m pip install --quiet --disable-pip-version-check "./py[test]"
        exec target/bench-venv/bin/python bench/vec_bench.py
    fi
    case "{{what}}" in convert|fsync|kitchen) ;; *) bench/setup_bench.sh ;; esac
    cargo build --release -p pdt-cli
    {{python}} bench/{{what}}_bench.py --pdt {{root}}/target/release/pdt

# Format the Rust code.
fmt:
    cargo fmt --all

# Formatting and clippy, warnings are errors.
lint:
    cargo fmt --all --check
    cargo clippy --workspace --all-targets -- -D warnings
