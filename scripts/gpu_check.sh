#!/usr/bin/env bash
# The device check, for a machine with a GPU (or lavapipe's software Vulkan): the paper's default
# model (3 x 128, batch 64, K 20) pre-trained on the shipped hopper data on the CPU and on
# `--device wgpu`, same seed, dropout 0. Prints both devices' steps/s and the action loss of each
# of the first 20 steps side by side (the devices should compute the same run), and writes it
# all to OUT (default out/gpu_check.txt).
#
#     scripts/gpu_check.sh [PDT_BINARY] [--steps N] [--out FILE]
#
# It needs only the binary (built with `--features wgpu` for the wgpu half: `cargo build
# --release -p pdt-cli --features wgpu`), libmujoco (`MUJOCO_LIB_DIR`, else the checkout's
# .venv/mujoco-link) and datasets/hopper-medium-replay, so it can be carried to a machine with
# no network. Without a wgpu build, or without a Vulkan device, the wgpu half prints pdt's
# one-line reason and the CPU half still runs.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
pdt="$root/target/release/pdt"
steps=200
out="$root/out/gpu_check.txt"
while [ $# -gt 0 ]; do
    case "$1" in
        --steps) steps="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
        *) pdt="$1"; shift ;;
    esac
done
[ -x "$pdt" ] || { echo "gpu_check: no pdt binary at $pdt (build it, or pass its path)" >&2; exit 1; }
data="$root/datasets/hopper-medium-replay"
[ -f "$data/manifest.json" ] || { echo "gpu_check: the shipped dataset is missing at $data" >&2; exit 1; }
lib="${MUJOCO_LIB_DIR:-$root/.venv/mujoco-link}"
export LD_LIBRARY_PATH="$lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
mkdir -p "$(dirname "$out")"

# The defaults are the paper's model; only dropout is turned off, so both devices' runs are
# deterministic and comparable step by step.
printf '[model]\ndropout = 0.0\n[train]\nlog_every = 1\nwarmup_steps = 10\n' > "$work/trace.toml"
printf '[model]\ndropout = 0.0\n[train]\nlog_every = 50\n' > "$work/time.toml"

field() { grep -o "\"$1\": *[-0-9.eE+]*" "$2" | head -1 | sed 's/.*: *//'; }

run() { # device -> prints "steps/s" or the error line; leaves $work/DEVICE.{trace,time}
    local device="$1"
    if ! "$pdt" pretrain --data "$data" --steps 20 --seed 0 --config "$work/trace.toml" \
            --device "$device" --threads 0 --out "$work/$device-trace.mpk" --json \
            > "$work/$device-trace.json" 2> "$work/$device.err"; then
        tail -1 "$work/$device.err"
        return 1
    fi
    "$pdt" pretrain --data "$data" --steps "$steps" --seed 0 --config "$work/time.toml" \
        --device "$device" --threads 0 --out "$work/$device-time.mpk" --json \
        > "$work/$device-time.json" 2> "$work/$device.err" || { tail -1 "$work/$device.err"; return 1; }
    field steps_per_s "$work/$device-time.json"
}

losses() { # device -> the first 20 steps' action losses, one per line
    grep -o '"loss_action": *[-0-9.eE+]*' "$work/$1-trace.run/metrics.jsonl" 2>/dev/null \
        | sed 's/.*: *//' || true
}

{
    echo "pdt: $("$pdt" --version)"
    echo "model: the defaults (3 x 128, batch 64, K 20), dropout 0, seed 0; data: datasets/hopper-medium-replay"
    echo "host: $(nproc) CPU threads; $(command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name --format=csv,noheader | head -1 || echo 'no nvidia-smi')"
    cpu="$(run cpu)" || { echo "cpu: $cpu"; exit 1; }
    echo "cpu:  $cpu steps/s ($steps steps)"
    if gpu="$(run wgpu)"; then
        echo "wgpu: $gpu steps/s ($steps steps)"
        echo
        echo "step  cpu loss_action  wgpu loss_action"
        paste <(losses cpu) <(losses wgpu) | awk '{ printf "%4d  %15s  %16s\n", NR, $1, $2 }'
    else
        echo "wgpu: not run: $gpu"
        echo
        echo "step  cpu loss_action"
        losses cpu | awk '{ printf "%4d  %15s\n", NR, $1 }'
    fi
} | tee "$out"
