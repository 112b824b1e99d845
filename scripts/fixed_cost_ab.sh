#!/usr/bin/env bash
# Before/after timings of the fixed cost of a frame in one sitting (issue 21), alternating
# two checkouts round by round so that both see the same load:
#   scripts/fixed_cost_ab.sh BEFORE_CHECKOUT AFTER_CHECKOUT OUT_DIR [ROUNDS]
# Per round and checkout: bench frame at 16^2 (still, 50 renders; moving, 50), bench floor at
# 512^2 (15 rounds) and bench frame at 512^2 moving (15), as <name>_<command>_<round>.json;
# then OUT_DIR/summary.md (python -m validation.profile --ab-summary OUT_DIR).
set -euo pipefail
before=$(realpath "$1"); after=$(realpath "$2"); out=$(realpath -m "$3"); rounds=${4:-6}
py=${PYTHON:-python}
mkdir -p "$out"
for i in $(seq "$rounds"); do
    for tree in "$before" "$after"; do
        name=$([ "$tree" = "$before" ] && echo before || echo after)
        run() { (cd "$tree" && PYTHONPATH="$tree" "$py" -m validation.bench "$@" >/dev/null); }
        run frame --res 16 --repeats 50 -o "$out/${name}_f16_$i.json"
        run frame --res 16 --repeats 50 --moving -o "$out/${name}_f16m_$i.json"
        run floor --res 512 --repeats 15 -o "$out/${name}_floor512_$i.json"
        run frame --res 512 --repeats 15 --moving -o "$out/${name}_f512m_$i.json"
        echo "round $i $name: load $(cut -d' ' -f1 /proc/loadavg)" | tee -a "$out/load.txt"
    done
done
(cd "$after" && PYTHONPATH="$after" "$py" -m validation.profile --ab-summary "$out")
