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

# Run the main job on a small dataset: convert, pre-train reward-free, fine-tune on 10 labelled
# trajectories, train the Decision Transformer baseline on the same 10, and show the results.
demo: setup
    cargo build --quiet -p pdt-cli
    {{python}} scripts/demo_hdf5.py out/demo/hopper-medium-v2.hdf5
    {{pdt}} convert out/demo/hopper-medium-v2.hdf5 -o out/demo/hopper-medium --force
    {{pdt}} inspect out/demo/hopper-medium --verify
    {{pdt}} export out/demo/hopper-medium -o out/demo/exported.hdf5 --force
    {{pdt}} convert out/demo/exported.hdf5 -o out/demo/round-trip --env hopper --force --json \
        | {{python}} -c 'import json,sys; a=json.load(open("out/demo/hopper-medium/manifest.json")); b=json.load(sys.stdin); print("round trip lossless:", a["content_sha256"] == b["content_sha256"])'
    {{pdt}} pretrain --data out/demo/hopper-medium --steps 300 --config configs/demo.toml --out out/demo/pre.mpk --force
    {{pdt}} finetune --checkpoint out/demo/pre.mpk --data out/demo/hopper-medium --trajectories 10 --steps 300 --config configs/demo.toml --out out/demo/ft.mpk --force
    {{pdt}} train dt --data out/demo/hopper-medium --trajectories 10 --steps 300 --config configs/demo.toml --out out/demo/dt.mpk --force
    {{pdt}} checkpoint out/demo/ft.mpk

# Every test: Rust unit and integration tests, then the Python end-to-end tests.
test: setup
    cargo build --workspace --all-targets
    cargo test --workspace
    {{python}} -m pytest tests/py -q

# Benchmarks against the Python references (`just bench convert`, `train`, `eval`); not tests.
bench what="convert": setup
    if [ "{{what}}" != convert ]; then bench/setup_bench.sh; fi
    cargo build --release -p pdt-cli
    {{python}} bench/{{what}}_bench.py --pdt {{root}}/target/release/pdt

# Format the Rust code.
fmt:
    cargo fmt --all

# Formatting and clippy, warnings are errors.
lint:
    cargo fmt --all --check
    cargo clippy --workspace --all-targets -- -D warnings
