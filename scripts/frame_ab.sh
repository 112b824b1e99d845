#!/usr/bin/env bash
# Before/after warm frame times of several scenes in one sitting, alternating two checkouts
# round by round so that both see the same load:
#   scripts/frame_ab.sh BEFORE_CHECKOUT AFTER_CHECKOUT OUT_DIR RES ROUNDS SCENE...
# (BENCH_ARGS: more arguments of bench frame, e.g. "--slice-spacing 4 --gamma-samples 64";
# ROUNDS 0 only rewrites the summary of the rounds already in OUT_DIR)
# Per round, checkout and scene: bench frame (15 renders) as <name>_<scene>_<round>.json;
# then OUT_DIR/summary.md: per scene the median over rounds of each checkout's median frame
# and envelope stage (the checks), and the frames' ratio (after / before).
set -euo pipefail
before=$(realpath "$1"); after=$(realpath "$2"); out=$(realpath -m "$3"); res=$4; rounds=$5
shift 5
py=${PYTHON:-python}
mkdir -p "$out"
for i in $(seq "$rounds"); do
    for tree in "$before" "$after"; do
        name=$([ "$tree" = "$before" ] && echo before || echo after)
        for scene in "$@"; do
            (cd "$tree" && PYTHONPATH="$tree" "$py" -m validation.bench frame --scene "$scene" \
                --res "$res" --repeats 15 ${BENCH_ARGS:-} -o "$out/${name}_${scene}_$i.json" >/dev/null)
        done
        echo "round $i $name: load $(cut -d' ' -f1 /proc/loadavg)" | tee -a "$out/load.txt"
    done
done
BENCH_ARGS=${BENCH_ARGS:-} "$py" - "$out" "$res" "$@" <<'PY'
import glob, json, os, statistics, sys
out, res, scenes = sys.argv[1], sys.argv[2], sys.argv[3:]
extra = os.environ["BENCH_ARGS"]
def stage(path, name):
    return json.load(open(path))["stages_ms"][name]["median"]
lines = [f"# Frame A/B at {res}^2 (scripts/frame_ab.sh: medians over the rounds of each "
         "round's median, ms; envelope: the checks' stage)" + (
             f", bench frame {extra}" if extra else ""), "",
         "| scene | frame before | frame after | after / before | envelope before | "
         "envelope after |", "|---|---|---|---|---|---|"]
for s in scenes:
    (fb, eb), (fa, ea) = [[statistics.median([stage(p, k) for p in
                                              glob.glob(f"{out}/{n}_{s}_*.json")])
                           for k in ("total", "envelope")] for n in ("before", "after")]
    lines.append(f"| {s} | {fb:.1f} | {fa:.1f} | {fa / fb:.3f} | {eb:.1f} | {ea:.1f} |")
open(f"{out}/summary.md", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
PY
