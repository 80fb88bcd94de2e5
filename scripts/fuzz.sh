#!/usr/bin/env bash
# `just fuzz [SECONDS]`: every pdt-fuzz target for SECONDS (default 60) on a fresh corpus of
# real files (tests/faults/make_corpus.py), under 3 GB of address space, so that an allocation
# over 2 GB aborts. The readers' own error lines go to target/fuzz.log; the summary and any
# failure are shown here, and a failing input stays in fuzz/crashes/.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-60}"
python=".venv/bin/python"
scripts/build.sh
"$python" tests/faults/make_corpus.py target/debug/pdt target/fuzz-corpus
status=0
(ulimit -v 3000000 && exec target/debug/pdt-fuzz all --corpus target/fuzz-corpus --seconds "$seconds" \
    --crashes fuzz/crashes) > target/fuzz.log 2>&1 || status=$?
grep -E '^pdt-fuzz:|memory allocation of' target/fuzz.log || true
if [ "$status" -ne 0 ]; then
    echo "fuzz: failed (exit $status); inputs kept in fuzz/crashes/, the whole log in target/fuzz.log" >&2
    ls fuzz/crashes 2>/dev/null | tail -5 >&2 || true
fi
exit "$status"
