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
        from distributed import Client, LocalCluster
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
