"""Write every stage of a Result to a folder: EXR (linear data), PNG (a look), a Graphviz
``.dot`` of one slice's min-max tree (the report's validation aid) and a table plot."""
from __future__ import annotations

import json
import os
import shutil
import tempfile

import numpy as np

from .exr import write_exr

DOT_LEVELS = 6   # tree levels drawn in the .dot file (2^6 - 1 = 63 nodes)


def _png(path, data, cmap="magma"):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    a = np.asarray(data, np.float64)
    finite = a[np.isfinite(a)]
    lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
    if a.ndim == 3:   # colour: exposure at the 99th percentile, sRGB-ish gamma
        plt.imsave(path, np.clip(np.nan_to_num(a / max(hi, 1e-30)), 0, 1) ** (1 / 2.2))
    else:
        plt.imsave(path, np.nan_to_num(a, nan=lo, posinf=hi, neginf=lo), cmap=cmap,
                   vmin=lo, vmax=hi if hi > lo else lo + 1)


def tree_dot(tmin: np.ndarray, tmax: np.ndarray, levels: int = DOT_LEVELS) -> str:
    """Graphviz text of the top ``levels`` of one slice's heap-ordered min-max tree."""
    lines = ["digraph minmax {", "  node [shape=box, fontname=monospace];"]
    last = min(len(tmin), 2 ** levels)
    for k in range(1, last):
        lines.append(f'  n{k} [label="{k}\\nmin {tmin[k]:.4g}\\nmax {tmax[k]:.4g}"];')
        for c in (2 * k, 2 * k + 1):
            if c < last:
                lines.append(f"  n{k} -> n{c};")
    lines.append("}")
    return "\n".join(lines) + "\n"


def _plot_tables(path, stages):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    for c, s in enumerate(stages["singular_values"]):
        ax[0].semilogy(s / s[0], "o-", ms=3, label=f"channel {c}")
    ax[0].set(title="singular values / s0", xlabel="index")
    ax[0].legend()
    for m, a in enumerate(stages["lowrank_A"][0]):
        ax[1].plot(a, label=f"A_{m}(beta)")
    for m, g in enumerate(stages["lowrank_G"][0]):
        ax[2].plot(np.linspace(0, 1, g.size), g, label=f"G_{m}(u)")
    ax[1].set(title="A_m(beta) (channel 0)", xlabel="beta sample")
    ax[2].set(title="G_m(u) (channel 0)", xlabel="u = gamma / (pi - beta)")
    ax[1].legend(fontsize=7)
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def pass_prefixes(stages, name: str) -> list[str]:
    """The key prefixes of the light passes that have the stage ``name``, sorted: "" for one
    light, "<id>/" for each of several, and "<channel>/" within a coloured texture's."""
    return sorted(k[:-len(name)] for k in stages if k == name or k.endswith("/" + name))


def dump_stages(result, folder: str, slice_index: int | None = None) -> list[str]:
    """Write all of ``result``'s stages into ``folder`` (replaced whole, atomically); a light's
    stages of a scene with several (``"<id>/<name>"``) go to its subfolder. Returns the files,
    relative to ``folder``."""
    parent = os.path.dirname(os.path.abspath(folder))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".stages-", dir=parent)

    def at(name):
        path = os.path.join(tmp, name)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        return path
    try:
        st = result.stages
        for name in ("image", "inscatter", "surface"):
            write_exr(at(name + ".exr"), getattr(result, name))
            _png(at(name + ".png"), getattr(result, name))
        for name, a in st.items():
            if not name.endswith("singular_values") and (
                    a.ndim == 2 or (a.ndim == 3 and a.shape[-1] == 3)):
                data = a.astype(np.float32)
                write_exr(at(name + ".exr"), data)
                _png(at(name + ".png"), data)
        for pre in pass_prefixes(st, "minmax_min"):
            S = st[pre + "minmax_min"].shape[0]
            i = S // 2 if slice_index is None else slice_index
            if not 0 <= i < S:
                raise ValueError(f"--dot-slice {i} out of range: the render has {S} slices")
            with open(at(f"{pre}minmax_slice{i}.dot"), "w") as f:
                f.write(tree_dot(st[pre + "minmax_min"][i], st[pre + "minmax_max"][i]))
        for pre in pass_prefixes(st, "lowrank_A"):     # the sun's passes have no tables
            tables = {k: st[pre + k] for k in ("lowrank_A", "lowrank_G", "singular_values")}
            _plot_tables(at(pre + "lowrank_tables.png"), tables)
            np.savez_compressed(at(pre + "lowrank.npz"), A=tables["lowrank_A"],
                                G=tables["lowrank_G"], singular_values=tables["singular_values"])
        with open(at("result.json"), "w") as f:
            json.dump({"timings": result.timings, "settings": result.settings,
                       "skipped": result.skipped, "warnings": result.warnings}, f, indent=2,
                      default=str)
        if os.path.isdir(folder):
            shutil.rmtree(folder)
        os.replace(tmp, folder)
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp)
    return sorted(os.path.relpath(os.path.join(d, f), folder)
                  for d, _, files in os.walk(folder) for f in files)
