#!/usr/bin/env bash
# `just wheel`: dist/pdt_py-VERSION-cp39-abi3-manylinux_*.whl, the wheel a user or a Ray node
# installs (`pip install --find-links dist "pdt-py[ray]"`), then proof that it installs.
#
# 1. `pip wheel ./py`: maturin's release build (one wheel for every CPython >= 3.9: abi3).
# 2. `auditwheel repair --exclude libmujoco.so.*`: checks the extension against the manylinux
#    policies and gives it the oldest platform tag its glibc symbols allow. libmujoco is left out
#    on purpose: the extension loads the `mujoco` wheel's own copy (rpath $ORIGIN/../mujoco), so a
#    process that also imports mujoco has one library (SPEC.md §3).
# 3. A fresh venv installs it from dist/ alone (its dependencies from the index), runs it, and
#    runs py/tests' Python-ecosystem tests against it: gymnasium envs and wrappers, the vector
#    env, registry datasets by name, mypy --strict on the typed API, the quickstart.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
py="${PYTHON:-python3}"
tools="$root/target/wheel-tools"
raw="$root/target/wheel-raw"
check="$root/target/wheel-check"
pipq=(-m pip install --quiet --disable-pip-version-check)

if [ ! -x "$tools/bin/auditwheel" ]; then
    echo "wheel: installing auditwheel and patchelf into $tools" >&2
    "$py" -m venv "$tools"
    "$tools/bin/python" "${pipq[@]}" "auditwheel==6.8.2" "patchelf==0.19.3.0"
fi
rm -rf "$raw" && mkdir -p "$raw" "$root/dist"
echo "wheel: pip wheel ./py (release build; a few minutes when burn is already built, 20+ from scratch)" >&2
"$py" -m pip wheel --quiet --disable-pip-version-check --no-deps -w "$raw" "$root/py"
built=("$raw"/pdt_py-*.whl)
[ "${#built[@]}" -eq 1 ] || { echo "wheel: expected one wheel in $raw, found ${#built[@]}" >&2; exit 1; }
version="$(basename "${built[0]}" | cut -d- -f2)"
rm -f "$root"/dist/pdt_py-"$version"-*.whl
PATH="$tools/bin:$PATH" auditwheel repair --exclude 'libmujoco.so.*' -w "$root/dist" "${built[0]}" >&2
wheel=("$root"/dist/pdt_py-"$version"-*manylinux*.whl)
[ -f "${wheel[0]}" ] || { echo "wheel: auditwheel wrote no manylinux wheel to dist/" >&2; exit 1; }
# `auditwheel show`: the symbols must allow a manylinux tag, and the one external library must be
# libmujoco (which the mujoco wheel provides, so show's overall verdict stays "linux").
"$tools/bin/auditwheel" show --json "${wheel[0]}" > "$raw/show.json"
"$py" - "$raw/show.json" <<'EOF'
import json, sys
d = json.load(open(sys.argv[1]))
tag, libs = d["sym_tag"], sorted(d["external_libs"])
others = [lib for lib in libs if not lib.startswith("libmujoco.so")]
if not tag.startswith("manylinux") or others:
    sys.exit(f"wheel: auditwheel show: symbols allow {tag}; external libraries besides libmujoco: {others}")
print(f"wheel: auditwheel show: symbols allow {tag}; external: {libs} (the mujoco wheel's)", file=sys.stderr)
EOF

echo "wheel: installing $(basename "${wheel[0]}") into a fresh venv ($check)" >&2
rm -rf "$check"
"$py" -m venv "$check"
"$check/bin/python" "${pipq[@]}" --only-binary pdt-py --find-links "$root/dist" "pdt-py[gym,test]==$version"
cd "$check"
"$check/bin/python" - <<'EOF'
import subprocess, sys
import pdt
env = pdt.make_env("hopper")
obs, _ = env.reset(seed=0)
assert obs.shape == (11,), obs.shape
out = subprocess.run([sys.executable, "-m", "pdt", "--version"], capture_output=True, text=True, check=True)
assert out.stdout.strip() == f"pdt {pdt.__version__}", out.stdout
print(f"wheel: pdt {pdt.__version__} imports, steps MuJoCo and runs `python -m pdt` from the installed wheel")
EOF
"$check/bin/pdt" --version >/dev/null
echo "wheel: py/tests' gymnasium, vector env, registry, typing and quickstart tests on the wheel" >&2
(cd "$root/py/tests" && "$check/bin/python" -m pytest -q -p no:cacheprovider test_gym.py \
    test_datasets.py test_typing.py test_quickstart.py >&2)
echo "${wheel[0]}"
