#!/usr/bin/env bash
# Idempotent: installs bench/requirements-bench.txt (torch, see there why with its CUDA
# wheels) into the project's .venv, after scripts/setup.sh. Fast when already installed: a
# stamp of the requirements file plus a metadata check (no `import torch`).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.venv"
req="$root/bench/requirements-bench.txt"
stamp="$venv/.pdt-bench-setup-$(sha256sum "$req" | cut -c1-16)"

if [ ! -x "$venv/bin/python" ]; then
    "$root/scripts/setup.sh"
fi
want="$(sed -n 's/^torch==\([^ ]*\).*/\1/p' "$req")"
have="$("$venv/bin/python" -c 'import importlib.metadata as m; print(m.version("torch"))' 2>/dev/null || true)"
if [ -f "$stamp" ] && [ "${have%%+*}" = "$want" ]; then
    exit 0
fi
echo "setup_bench: installing torch==$want into .venv (about 2.5 GB of CUDA wheels come with it; the benchmark runs on the CPU)" >&2
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
"$venv/bin/python" -c 'import torch; torch.ones(2) @ torch.ones(2)' \
    || { echo "setup_bench: torch is installed but does not run" >&2; exit 1; }
rm -f "$venv"/.pdt-bench-setup-*
touch "$stamp"
