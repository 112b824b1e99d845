"""The point lights' rectify stage before and after a change, in one sitting (issue 21):

    python scripts/rectify_ab.py BEFORE_CHECKOUT AFTER_CHECKOUT OUT_DIR [ROUNDS]

Per round, each of the four bench scenes at 256^2 and 512^2 and shafts_point at 16^2 runs
``python -m validation.bench frame --repeats 15`` (warm renders, ``Result.timings``) three
times in turn: BEFORE at its defaults, BEFORE with ``--rectify-step 1`` (every light ray
traced) and AFTER at its defaults, so that all three see the same load. OUT_DIR gets
``rectify_ab.json`` (every run's median rectify stage and frame total, ms) and
``rectify_ab.md``: per case and variant their medians over the rounds, and the 1-minute
load average at the start of each round.
"""
import json
import os
import statistics
import subprocess
import sys
import tempfile

CASES = [(s, r) for r in (256, 512)
         for s in ("shafts_point", "facing_light", "spot_window", "colonnade")] + [
    ("shafts_point", 16)]
VARIANTS = [("before", "BEFORE", []), ("before_step1", "BEFORE", ["--rectify-step", "1"]),
            ("after", "AFTER", [])]


def bench(tree: str, scene: str, res: int, flags: list) -> tuple:
    """One ``bench frame`` run in checkout ``tree``: its median rectify stage and frame
    total (ms)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "frame.json")
        subprocess.run([sys.executable, "-m", "validation.bench", "frame", "--scene", scene,
                        "--res", str(res), "--repeats", "15", "-o", out, *flags], cwd=tree,
                       env={**os.environ, "PYTHONPATH": tree}, check=True,
                       stdout=subprocess.DEVNULL)
        with open(out) as f:
            ms = json.load(f)["stages_ms"]
    return ms["rectify"]["median"], ms["total"]["median"]


def main(before: str, after: str, out: str, rounds: int) -> None:
    trees = {"BEFORE": os.path.realpath(before), "AFTER": os.path.realpath(after)}
    out = os.path.realpath(out)
    os.makedirs(out, exist_ok=True)
    runs, load = {}, []
    for _ in range(rounds):
        load.append(os.getloadavg()[0])
        for scene, res in CASES:
            for name, tree, flags in VARIANTS:
                runs.setdefault((scene, res, name), []).append(
                    bench(trees[tree], scene, res, flags))
    rows = []
    for scene, res in CASES:
        med = {name: [statistics.median(x[k] for x in runs[(scene, res, name)]) for k in (0, 1)]
               for name, _, _ in VARIANTS}
        rows.append({"scene": scene, "res": res, **{
            f"{name}_{q}_ms": round(med[name][k], 2) for name, _, _ in VARIANTS
            for k, q in enumerate(("rectify", "total"))}, "runs_ms": {
            name: runs[(scene, res, name)] for name, _, _ in VARIANTS}})
    with open(os.path.join(out, "rectify_ab.json"), "w") as f:
        json.dump({"rounds": rounds, "load_1min": load, "before": trees["BEFORE"],
                   "after": trees["AFTER"], "rows": rows}, f, indent=1)
    loads = ", ".join(f"{x:.1f}" for x in load)
    lines = [(f"rectify stage / frame total, ms (medians over {rounds} rounds of 15-frame "
              f"medians; load at the rounds' starts {loads})"), "",
             "| scene | res | before (step 4) | before, step 1 | after (default) |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['res']}² | " + " | ".join(
            f"{r[f'{n}_rectify_ms']:.2f} / {r[f'{n}_total_ms']:.1f}" for n, _, _ in VARIANTS)
            + " |")
    with open(os.path.join(out, "rectify_ab.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]) if len(sys.argv) > 4 else 3)
