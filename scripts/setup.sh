#!/usr/bin/env bash
# Idempotent setup: a .venv with the pinned Python packages, and the link directory that
# mujoco-rs's build script needs (a file named exactly libmujoco.so, SPEC.md §3).
# Fast when everything is already there: it compares a stamp of requirements-dev.txt.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.venv"
req="$root/requirements-dev.txt"
stamp="$venv/.pdt-setup-$(sha256sum "$req" | cut -c1-16)"

if [ ! -x "$venv/bin/python" ]; then
    echo "setup: creating $venv" >&2
    python3 -m venv "$venv"
fi
if [ ! -f "$stamp" ]; then
    echo "setup: installing $(grep -cv '^#' "$req") Python packages into .venv" >&2
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
    rm -f "$venv"/.pdt-setup-*
    touch "$stamp"
fi

link="$venv/mujoco-link"
if [ ! -e "$link/libmujoco.so" ]; then
    lib="$("$venv/bin/python" - <<'PY'
import glob, os, mujoco
d = os.path.dirname(mujoco.__file__)
libs = sorted(glob.glob(os.path.join(d, "libmujoco.so.*")))
print(libs[-1] if libs else "")
PY
)"
    if [ -z "$lib" ]; then
        echo "setup: the mujoco wheel has no libmujoco.so.*" >&2
        exit 1
    fi
    mkdir -p "$link"
    ln -sf "$lib" "$link/libmujoco.so"
fi

# Debian packages the tests need, installed with apt when missing.
apt_install() {
    echo "setup: installing $* (apt)" >&2
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get install -y -qq "$@" >/dev/null || {
        $sudo apt-get update -qq && $sudo apt-get install -y -qq "$@" >/dev/null
    }
}
# strace: tests/py/test_durable.py watches the system calls that put outputs in place.
command -v strace >/dev/null 2>&1 || apt_install strace
# (grep reads all of ldconfig's list: `grep -q` stops early, ldconfig dies of SIGPIPE, and
# pipefail counts the check as failed, so the packages would install again each time.)
# Mesa's EGL: py/tests draw frames without a display (MUJOCO_GL=egl: check_env, RecordVideo).
ldconfig -p | grep 'libEGL_mesa\.so' >/dev/null || apt_install libegl1 libegl-mesa0 libgl1 libopengl0
# A Vulkan device for `--device wgpu`: the loader, and lavapipe (Mesa's Vulkan on the CPU) where
# no driver is installed; `just test-wgpu` trains on it against the CPU. Only that recipe needs
# it, so a failed install is said and set-up goes on (`--device wgpu` then names the packages).
vulkan_missing() { echo "setup: could not install $1; --device wgpu needs it (docs/DEVICES.md)" >&2; }
ldconfig -p | grep 'libvulkan\.so\.1' >/dev/null || apt_install libvulkan1 || vulkan_missing libvulkan1
compgen -G '/usr/share/vulkan/icd.d/*.json' >/dev/null || compgen -G '/etc/vulkan/icd.d/*.json' >/dev/null ||
    apt_install mesa-vulkan-drivers || vulkan_missing mesa-vulkan-drivers
