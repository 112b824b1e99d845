"""Long runs on Dask distributed (issue 19): the one module of the project that knows Dask.

``--cluster`` (``parse_cluster``) is absent (everything in this process; Dask is not
imported), ``local`` / ``local:N`` (a ``LocalCluster`` of N worker processes on this machine,
N = its cores by default) or a scheduler address (``tcp://host:8786``, workers started with
``dask worker ADDRESS --nthreads 1`` in the project's environment). ``connect`` starts or
joins the cluster, checks every worker (``check_workers``: one task thread each, the same
Python, Mitsuba, Dr.Jit, numpy, Dask, Mitsuba variant, LLVM major version and project code as
here, else ``ClusterError`` naming the worker and what differs) and closes what it started.

``completed(fn, tasks, client)`` runs ``fn(task)`` for every task, in this process or one
Dask task each, and yields ``(index, value, worker)`` as they finish, under a progress bar.
A task carries plain data (scene paths, settings), never a Mitsuba object. On a worker each
task first runs ``_prepare``: its environment is checked once per process (a worker that
joined after ``connect``) and Dr.Jit's thread count is set to the worker's share of its
host's cores, ``cores // workers on that host`` (two workers on two cores: one thread each).

Faults: a worker that dies is Dask's to survive: the scheduler reruns its tasks elsewhere
(``distributed.scheduler.allowed-failures``, 3 by default; beyond that ``KilledWorker``). A
task that raises fails the run at once with ``TaskFailed`` naming the task (no ``retries``:
a deterministic error would only repeat), and the tasks not yet finished are cancelled.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import uuid
from dataclasses import dataclass
from urllib.parse import urlsplit

HELP = ("run the tasks on Dask: 'local' (a LocalCluster, one worker process per core), "
        "'local:N' (N worker processes) or a scheduler address (tcp://host:8786); "
        "absent: in this process")
LOCAL = "local"                 # the worker name yielded by ``completed`` without a cluster
CONNECT_TIMEOUT_S = 30.0        # a scheduler that does not answer, or has no worker, by then


class ClusterError(RuntimeError):
    """The cluster cannot be used (bad ``--cluster``, no scheduler, a mismatching worker)."""


class TaskFailed(ClusterError):
    """A task raised on a worker; the message names the task and the error."""


@dataclass(frozen=True)
class ClusterSpec:
    """``kind`` "local" (``workers`` processes on this machine) or "address"."""
    kind: str
    workers: int = 0
    address: str = ""

    @property
    def text(self) -> str:
        """The ``--cluster`` value that gives this spec."""
        return f"local:{self.workers}" if self.kind == "local" else self.address


def parse_cluster(text: str | None) -> ClusterSpec | None:
    """``None``/"" -> ``None`` (no cluster); "local[:N]"; "tcp://host:port" (or tls://)."""
    if not text:
        return None
    if text == "local" or text.startswith("local:"):
        n = text[len("local:"):] if ":" in text else str(cores())
        if not (n.isdigit() and int(n) >= 1):
            raise ClusterError(f"--cluster {text!r}: N in local:N must be an integer >= 1")
        return ClusterSpec("local", workers=int(n))
    parts = urlsplit(text)
    if parts.scheme in ("tcp", "tls") and parts.hostname and parts.port:
        return ClusterSpec("address", address=text)
    raise ClusterError(f"--cluster {text!r}: supported are 'local', 'local:N' and a scheduler "
                       "address such as tcp://host:8786")


def cores() -> int:
    """Cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def code_fingerprint() -> str:
    """sha256 over the paths and contents of the ``epi_scatter`` and ``validation`` sources
    that this process imports (the same tasks must run the same code)."""
    import epi_scatter
    h = hashlib.sha256()
    for pkg in (epi_scatter.__file__, __file__):
        root = os.path.dirname(os.path.abspath(pkg))
        for folder, dirs, files in sorted(os.walk(root)):
            dirs.sort()
            for name in sorted(f for f in files if f.endswith(".py")):
                path = os.path.join(folder, name)
                h.update(os.path.relpath(path, os.path.dirname(root)).encode() + b"\0")
                with open(path, "rb") as f:
                    h.update(f.read() + b"\0")
    return h.hexdigest()


def environment() -> dict:
    """What a worker must share with the client: versions, Mitsuba variant, LLVM major version
    (``epi_scatter.llvm``: the library Dr.Jit was pointed at) and ``code_fingerprint``."""
    import epi_scatter  # noqa: F401  (selects LLVM and the variant first)
    import dask
    import distributed
    import drjit
    import mitsuba
    import numpy
    from epi_scatter.llvm import llvm_major
    return {"python": platform.python_version(), "mitsuba": mitsuba.__version__,
            "drjit": drjit.__version__, "numpy": numpy.__version__, "dask": dask.__version__,
            "distributed": distributed.__version__, "mitsuba_variant": mitsuba.variant(),
            "llvm_major": llvm_major(os.environ.get("DRJIT_LIBLLVM_PATH", "")),
            "code": code_fingerprint()}


def probe() -> dict:
    """``environment()`` of a worker, or {"error": why} when it cannot be built there."""
    try:
        return environment()
    except Exception as exc:          # reported by check_workers, with the worker's name
        return {"error": f"{type(exc).__name__}: {exc}"}


def _differences(worker: str, got, expected: dict) -> list[str]:
    if isinstance(got, BaseException):
        return [f"{worker}: cannot run the project's code ({type(got).__name__}: {got})"]
    if "error" in got:
        return [f"{worker}: its environment is incomplete ({got['error']})"]
    return [f"{worker}: other project code (sha256 of its epi_scatter and validation sources "
            f"{str(got.get(k))[:12]}, here {v[:12]}: another checkout or commit)" if k == "code"
            else f"{worker}: {k} {got.get(k)!r}, here {v!r}"
            for k, v in expected.items() if got.get(k) != v]


HOW_TO_START = ("start each worker in the project's environment: `cd CHECKOUT && "
                ".venv/bin/dask worker ADDRESS --nthreads 1` (README, 'Bigger than one machine')")


def check_workers(client, expected: dict | None = None) -> None:
    """Raise ``ClusterError`` unless every worker has one task thread and ``environment()``
    equal to this process's (``expected``)."""
    expected = expected or environment()
    info = client.scheduler_info(n_workers=-1)["workers"]
    problems = [f"{w}: {d['nthreads']} task threads (each task uses Dr.Jit's own thread pool: "
                "--nthreads 1)" for w, d in info.items() if d["nthreads"] != 1]
    for worker, got in client.run(probe, on_error="return").items():
        problems += _differences(worker, got, expected)
    if problems:
        raise ClusterError("workers do not match this environment:\n  " + "\n  ".join(problems)
                           + "\n" + HOW_TO_START)


class Connection:
    """What ``connect`` yields: the Dask ``client``, the ``spec``, the ``LocalCluster`` it
    started (``local``, else ``None``) and ``describe`` (for reports)."""

    def __init__(self, client, spec: ClusterSpec, local=None):
        self.client, self.spec, self.local = client, spec, local

    def describe(self) -> str:
        n = len(self.client.scheduler_info(n_workers=-1)["workers"])
        where = (f"LocalCluster of {self.spec.workers} processes" if self.spec.kind == "local"
                 else f"scheduler {self.spec.address}")
        return f"{where}, {n} workers"


class connect:
    """Context manager: ``with connect("local:2") as conn`` -> a checked ``Connection``
    (``None`` for no cluster); a LocalCluster it started is closed on exit."""

    def __init__(self, spec: ClusterSpec | str | None):
        self.spec = spec if isinstance(spec, ClusterSpec) or spec is None else parse_cluster(spec)
        self._client = self._cluster = None

    def __enter__(self) -> Connection | None:
        if self.spec is None:
            return None
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:
            raise ClusterError(f"--cluster needs Dask distributed ({exc}): pip install -e "
                               "'.[cluster]'") from exc
        try:
            if self.spec.kind == "local":
                self._cluster = LocalCluster(n_workers=self.spec.workers, threads_per_worker=1,
                                             processes=True, dashboard_address=":0")
                self._client = Client(self._cluster)
            else:
                try:
                    self._client = Client(self.spec.address, timeout=CONNECT_TIMEOUT_S)
                except OSError as exc:
                    raise ClusterError(f"--cluster {self.spec.address}: no scheduler answers "
                                       f"({exc})") from exc
                try:
                    self._client.wait_for_workers(1, timeout=CONNECT_TIMEOUT_S)
                except TimeoutError as exc:
                    raise ClusterError(f"--cluster {self.spec.address}: no worker within "
                                       f"{CONNECT_TIMEOUT_S:g} s; {HOW_TO_START}") from exc
            check_workers(self._client)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return Connection(self._client, self.spec, self._cluster)

    def __exit__(self, *exc) -> None:
        for part in (self._client, self._cluster):
            if part is not None:
                part.close()
        self._client = self._cluster = None


_PREPARED: dict = {}             # per worker process: the (expected, counts) already applied


def _prepare(expected: dict, counts: dict) -> None:
    """On a worker, once per process and setting: check ``environment()`` against
    ``expected`` and set Dr.Jit's thread count to ``cores() // counts[host]``."""
    from distributed import get_worker
    key = repr((sorted(expected.items()), sorted(counts.items())))
    if _PREPARED.get("key") == key:
        return
    worker = get_worker().address
    problems = _differences(worker, probe(), expected)
    if problems:
        raise ClusterError("; ".join(problems) + "; " + HOW_TO_START)
    import drjit as dr
    dr.set_thread_count(max(1, cores() // counts.get(urlsplit(worker).hostname, 1)))
    _PREPARED["key"] = key


def _execute(fn, task, expected: dict, counts: dict):
    """The Dask task: ``_prepare``, then ``(fn(task), worker address)``."""
    from distributed import get_worker
    _prepare(expected, counts)
    return fn(task), get_worker().address


def completed(fn, tasks: list, conn: Connection | None = None, labels: list | None = None,
              desc: str = "tasks", unit: str = "task", progress: bool = True):
    """Yield ``(index, fn(tasks[index]), worker)`` for every task as it finishes.

    ``conn`` None: in this process, in order (worker ``LOCAL``), exceptions as raised.
    Otherwise one Dask task per element; ``labels[i]`` names task i in a ``TaskFailed``.
    Leaving the loop early cancels the tasks not yet finished.
    """
    from tqdm import tqdm
    with tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress) as bar:
        if conn is None:
            for i, task in enumerate(tasks):
                value = fn(task)
                bar.update()
                yield i, value, LOCAL
            return
        from distributed import as_completed
        client = conn.client
        workers = sorted(client.scheduler_info(n_workers=-1)["workers"])
        counts = {}
        for w in workers:
            counts[urlsplit(w).hostname] = counts.get(urlsplit(w).hostname, 0) + 1
        expected = environment()
        run = uuid.uuid4().hex[:8]
        futures = {}
        for i, task in enumerate(tasks):
            f = client.submit(_execute, fn, task, expected, counts, pure=False,
                              key=f"{desc.replace(' ', '_')}-{run}-{i}")
            futures[f] = i
        try:
            for f in as_completed(list(futures)):
                i = futures[f]
                if f.status != "finished":
                    exc = f.exception()
                    name = labels[i] if labels else f"task {i}"
                    raise TaskFailed(f"{name}: {type(exc).__name__}: {exc}") from exc
                value, worker = f.result()
                bar.update()
                yield i, value, worker
        finally:
            client.cancel([f for f in futures if not f.done()])


# ------------------------------------------------------------------------------------------------
# Measurement: serial against a LocalCluster, and the scaling model (reports/cluster.md)
# ------------------------------------------------------------------------------------------------

NET_KB_PER_S = 125e3             # 1 Gbit/s, the network assumed for the chunk-size rule


def _noop(x):
    return x


def _bytes(obj) -> int:
    """Pickled size (what Dask moves for a task's arguments or its result, less framing)."""
    import cloudpickle
    return len(cloudpickle.dumps(obj))


def _set_model(renders: list, oracle_s: float, workers: int, overhead_s: float) -> float:
    """Wall seconds of ``build_references`` on ``workers``: each render's K chunks of
    ``seconds / K`` run ``ceil(K / workers)`` rounds, renders one after another, K tasks of
    scheduler overhead each; the oracles here, serial."""
    return oracle_s + sum(-(-k // workers) * s / k + k * overhead_s for s, k in renders)


def measure(stems, res: int = 64, workers: int = 2, noop: int = 500,
            reference_res: int = 256, conn: Connection | None = None) -> dict:
    """Volpath references of ``stems`` (variant full, committed spp and chunks) at ``res``:
    wall seconds in this process and on ``local:workers`` (cluster start apart), results
    compared bit for bit; per-task overhead from ``noop`` no-op tasks; bytes per task; one
    chunk at ``REFERENCE_RES``; the model of the whole set from the committed references'
    own render times (``validation/references/*/<stem>.json``); ``reference_res``: the size
    of the one chunk timed (the references' 256); ``conn``: use this cluster instead of
    starting ``local:workers`` (no start time then)."""
    import glob
    import json
    import tempfile
    import time
    import numpy as np
    from validation import ground_truth as gt
    spp, chunks = gt.REFERENCE_SPP, gt.REFERENCE_CHUNKS
    paths = [os.path.join(gt.SCENE_DIR, s + ".xml") for s in stems]
    doc = {"scenes": list(stems), "res": res, "spp": spp, "chunks": chunks, "workers": workers,
           "cores": cores(), "noop": noop, "whole_set": sorted(stems) == gt.reference_stems(),
           "load_before": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory() as tmp:
        def run(folder, conn=None):
            t0 = time.perf_counter()
            metas = [gt.render_ground_truth(p, spp, chunks, "full", res, folder, False,
                                            cluster=conn) for p in paths]
            return time.perf_counter() - t0, metas
        serial_s, serial = run(os.path.join(tmp, "serial"))
        own, t0 = conn is None, time.perf_counter()
        with (connect(ClusterSpec("local", workers=workers)) if own
              else contextlib.nullcontext(conn)) as conn:
            start_s = round(time.perf_counter() - t0, 2) if own else None
            spread_s, spread = run(os.path.join(tmp, "cluster"), conn)
            t0 = time.perf_counter()
            for _ in completed(_noop, list(range(noop)), conn, progress=False):
                pass
            overhead_s = (time.perf_counter() - t0) / noop
            t0 = time.perf_counter()
            conn.client.gather(conn.client.map(_noop, range(noop), pure=False))
            dask_overhead_s = (time.perf_counter() - t0) / noop
        same = all(np.array_equal(a, b) for s in stems for a, b in zip(
            gt.load_ground_truth(os.path.join(tmp, "serial"), s, "full")[:2],
            gt.load_ground_truth(os.path.join(tmp, "cluster"), s, "full")[:2]))
        task = {"scene": paths[0], "scene_sha256": gt.file_sha256(paths[0]), "spp": spp,
                "chunks": chunks, "variant": "full", "res": reference_res,
                "integrator": "volpath", "crop": None, "seed": 0}
        gt.render_chunk(task)                         # compiles the kernels
        big = gt.render_chunk(dict(task, seed=1))
    doc.update(
        serial_s=round(serial_s, 2), cluster_s=round(spread_s, 2),
        cluster_start_s=start_s, identical=same,
        speedup=round(serial_s / spread_s, 3),
        chunk_s={"serial": round(sum(m["seconds"] for m in serial) / chunks / len(stems), 4),
                 "cluster": round(sum(m["seconds"] for m in spread) / chunks / len(stems), 4)},
        overhead_per_task_s=round(overhead_s, 5), dask_overhead_per_task_s=round(dask_overhead_s, 5),
        task_bytes=_bytes((_execute, task, environment(), {"127.0.0.1": workers})),
        result_bytes={"res": _bytes({"image": np.zeros((res, res, 3), np.float32),
                                     "seconds": 0.0}), "reference_res": _bytes(big)},
        reference_res=reference_res,
        reference_chunk_s=round(big["seconds"], 3), load_after=round(os.getloadavg()[0], 2))
    renders, oracle_s = [], 0.0
    for index in sorted(glob.glob(os.path.join(gt.REFERENCE_ROOT, "*", "*.json"))):
        stem = os.path.basename(os.path.dirname(index))
        if os.path.basename(index) != stem + ".json":
            continue
        with open(index) as f:
            ref = json.load(f)
        metas = list(ref["volpath"].values()) + [m for d in ref["diagnostics"].values()
                                                 for m in d.values()]
        renders += [(m["seconds"], m["settings"]["chunks"]) for m in metas]
        oracle_s += sum(o["seconds"] for o in ref["oracle"].values())
    doc["model"] = {
        "renders": len(renders), "tasks": sum(k for _, k in renders),
        "volpath_s": round(sum(s for s, _ in renders), 1), "oracle_s": round(oracle_s, 1),
        "wall_s": {str(w): round(_set_model(renders, oracle_s, w, overhead_s), 1)
                   for w in (1, 2, 10, 100)},
        "volpath_wall_s": {str(w): round(_set_model(renders, 0.0, w, overhead_s), 1)
                           for w in (1, 2, 10, 100)}}
    return doc


def markdown(doc: dict, command: str) -> str:
    """reports/cluster.md of ``measure``'s ``doc``."""
    m = doc["model"]
    kb = doc["result_bytes"]["reference_res"] / 1e3
    per = m["volpath_s"] / m["tasks"]
    c = doc["overhead_per_task_s"] + kb / NET_KB_PER_S
    mean_s = m["volpath_s"] / m["renders"]
    k100 = chunks_for(mean_s, doc["spp"], 100, c)
    nxt = min(k for k in range(k100 + 1, doc["spp"] + 1) if doc["spp"] % k == 0)
    return "\n".join([
        "# References on Dask: serial against a LocalCluster, and the scaling model", "",
        f"Command: `{command}`", "",
        f"Measured once on this {doc['cores']}-core machine (1-minute load average "
        f"{doc.get('load_before', '?')} before the run, {doc.get('load_after', '?')} after it). "
        + (f"**Every bundled scene** ({len(doc['scenes'])})" if doc.get("whole_set") else
           f"A **subset** of the bundled scenes: {', '.join(doc['scenes'])}")
        + f", variant full, at {doc['res']}x{doc['res']} with the committed {doc['spp']} spp in "
        f"{doc['chunks']} chunks (the committed references, 256x256 and every variant, are "
        f"{m['volpath_s'] / 60:.0f} min of volpath and {m['oracle_s'] / 60:.0f} min of oracle "
        "here, by their own recorded times).", "",
        "| | wall s |", "|---|---|",
        f"| serial, in one process ({doc['cores']} Dr.Jit threads) | {doc['serial_s']} |",
        f"| `--cluster local:{doc['workers']}` (1 thread per worker), renders | "
        f"{doc['cluster_s']} |",
        f"| its LocalCluster start | {doc['cluster_start_s']} |", "",
        f"Speed-up {doc['speedup']:.2f}x ({doc['serial_s'] / len(doc['scenes']):.1f} s per "
        "render serial); the images are "
        + ("identical bit for bit" if doc["identical"] else "**not** identical") + ". "
        f"Time per chunk: {doc['chunk_s']['serial']} s serial, {doc['chunk_s']['cluster']} s "
        "on a worker (each render's own clock). The workers share the cores that the serial "
        "run already uses through Dr.Jit's thread pool, so one machine gains little: "
        "`local:N` checks a set-up, and helps only where one process does not use all cores; "
        "the gain is in more machines (below).", "",
        "## Scaling model", "",
        f"- tasks: one per chunk; the whole set is {m['renders']} volpath renders (full, "
        f"inscatter, the follow-up renders), {m['tasks']} tasks",
        f"- task size: {doc['reference_chunk_s']} s for one chunk of {doc['spp'] // doc['chunks']} "
        f"spp at {doc['reference_res']}x{doc['reference_res']} ({doc['scenes'][0]}, this "
        f"process, all cores); the committed set averages {per:.1f} s per chunk",
        f"- bytes per task: {doc['task_bytes']} B to the worker (function reference, scene path "
        "and settings, the expected environment), "
        f"{doc['result_bytes']['reference_res']} B back at {doc['reference_res']}^2"
        + (f" ({doc['result_bytes']['res']} B at {doc['res']}^2)" if doc["res"] != doc[
            "reference_res"] else "") + ": the float32 image, 12 B per pixel",
        f"- scheduler overhead per task: {1e3 * doc['overhead_per_task_s']:.2f} ms ({doc['noop']} "
        "no-op tasks through the same path as a chunk, `completed`: submitted at once, "
        "gathered one by one); Dask alone (`client.map` + `gather` of the same no-op): "
        f"{1e3 * doc['dask_overhead_per_task_s']:.2f} ms",
        "- the set's wall time on W workers, each as fast per chunk as this machine in one "
        "process (one worker per machine), each render's chunks in ceil(K/W) rounds, renders "
        "one after another as `--all` does, the oracles in the client: "
        + ", ".join(f"W={w}: {s / 60:.1f} min" for w, s in m["wall_s"].items())
        + "; the volpath part alone: "
        + ", ".join(f"W={w}: {s / 60:.1f} min" for w, s in m["volpath_wall_s"].items()), "",
        f"With 100 workers the volpath part falls to about one chunk per render, and the "
        f"oracles ({m['oracle_s'] / 60:.0f} min, still in one process) are nearly all that is "
        f"left: they are the next thing to distribute. With {doc['chunks']} chunks per render, "
        f"{100 - doc['chunks']} of 100 workers idle; the rule below gives {k100} chunks "
        f"({100 - k100} idle), and several renders at once would fill the rest.", "",
        "## Choosing the chunk size", "",
        f"A chunk costs its work t = S / K (S: the render's seconds, K: chunks) plus c = "
        f"{1e3 * doc['overhead_per_task_s']:.1f} ms of scheduling and its {kb:.0f} kB at the "
        f"network's rate ({1e3 * kb / NET_KB_PER_S:.1f} ms at an assumed 1 Gbit/s): c = "
        f"{1e3 * c:.1f} ms. Rule: K is the largest divisor of spp with K <= W (one round: "
        "wall time S / K) whose chunks stay at t >= 100 c (overhead under 1 %), and K >= 32 "
        "(the variance of the mean is estimated from the K chunk means; the committed "
        f"choice). For the set's mean render (S = {mean_s:.0f} s at 256^2, {doc['spp']} spp) "
        f"on W = 100 that gives K = {k100} ({mean_s / k100:.2f} s per chunk): the next "
        f"divisor, K = {nxt}, " + (f"exceeds W" if nxt > 100 else
                                   f"would give {mean_s / nxt:.2f} s, under 100 c = "
                                   f"{100 * c:.2f} s") + ". A render then occupies "
        f"{k100} workers; filling 100 needs several renders at once, which `--all` does not "
        "do yet (it renders one after another). Another K gives other seeds per chunk: a "
        "different, equally valid estimate, bitwise the same only for the same spp and "
        "chunks.", ""])


def chunks_for(seconds: float, spp: int, workers: int, cost_s: float, least: int = 32) -> int:
    """The largest divisor K of ``spp`` with ``least <= K <= max(least, workers)`` and
    ``seconds / K >= 100 cost_s`` (else ``least``): see reports/cluster.md."""
    fit = [k for k in range(least, max(least, workers) + 1)
           if spp % k == 0 and seconds / k >= 100 * cost_s]
    return max(fit, default=least)


def main(argv=None) -> int:
    import argparse
    import json
    ap = argparse.ArgumentParser(prog="python -m validation.cluster", description=__doc__.split(
        "\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("measure", help="references serial against local:N; the scaling model")
    p.add_argument("--scenes", nargs="+", default=["shafts_point", "spot_window", "two_lights"],
                   help="scene stems, or 'all' (every bundled scene)")
    p.add_argument("--res", type=int, default=64)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--noop", type=int, default=500, help="no-op tasks for the overhead")
    p.add_argument("--reference-res", type=int, default=256, help="size of the one chunk "
                   "timed at the references' resolution (default 256)")
    p.add_argument("-o", "--output", default="reports/cluster", help="path without extension")
    args = ap.parse_args(argv)
    command = "python -m validation.cluster " + " ".join(argv if argv is not None else
                                                          __import__("sys").argv[1:])
    from validation import cluster      # this file runs as __main__: tasks need the module's
    from validation.ground_truth import reference_stems
    stems = reference_stems() if args.scenes == ["all"] else args.scenes
    doc = dict(cluster.measure(stems, args.res, args.workers, args.noop,
                               args.reference_res), command=command)   # own functions
    with open(args.output + ".md", "w") as f:
        f.write(cluster.markdown(doc, command) + "\n")
    with open(args.output + ".json", "w") as f:
        json.dump(doc, f, indent=1)
    print(f"wrote {args.output}.json, .md: serial {doc['serial_s']} s, local:{args.workers} "
          f"{doc['cluster_s']} s, identical: {doc['identical']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
