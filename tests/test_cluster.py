"""Dask runs (validation.cluster): the same references and stress records as in one process,
a killed worker survived, a worker of another environment refused, a failing task named once.

One LocalCluster of 2 worker processes serves the module (started and closed here)."""
import gc
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import epi_scatter  # noqa: F401  (LLVM + variant first)
import numpy as np
import pytest

from epi_scatter.exr import read_exr
from validation import cluster as cl
from validation import ground_truth as gt
from validation import stress
from test_ground_truth import SCENE_XML

distributed = pytest.importorskip("distributed")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENE = SCENE_XML.format(albedo=0.8, rfilter="box")      # rendered at 16x16 here
SPP, CHUNKS, RES = 32768, 16, 16    # 2048 spp per chunk: ~0.1 s of one core


@pytest.fixture(scope="module")
def conn():
    with cl.connect("local:2") as c:
        yield c
    gc.collect()     # what the closed cluster leaves warns here, not in a later module's test


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "tiny.xml"
    path.write_text(SCENE)
    return str(path)


@pytest.fixture(scope="module")
def serial(scene, tmp_path_factory):
    """The reference rendered in this process: (mean, variance, meta)."""
    out = tmp_path_factory.mktemp("serial")
    gt.render_ground_truth(scene, SPP, CHUNKS, "full", RES, str(out), progress=False)
    return gt.load_ground_truth(str(out), "tiny", "full")


def assert_same_reference(out, serial):
    mean, var, meta = gt.load_ground_truth(str(out), "tiny", "full")
    np.testing.assert_array_equal(mean, serial[0])
    np.testing.assert_array_equal(var, serial[1])
    assert {k: v for k, v in meta.items() if k != "seconds"} == {
        k: v for k, v in serial[2].items() if k != "seconds"}


def test_parse_cluster():
    assert cl.parse_cluster(None) is None and cl.parse_cluster("") is None
    assert cl.parse_cluster("local") == cl.ClusterSpec("local", workers=cl.cores())
    assert cl.parse_cluster("local:3") == cl.ClusterSpec("local", workers=3)
    assert cl.parse_cluster("tcp://10.0.0.1:8786").address == "tcp://10.0.0.1:8786"
    assert cl.parse_cluster("local:3").text == "local:3"
    for bad in ("local:0", "local:x", "10.0.0.1:8786", "tcp://host", "cluster"):
        with pytest.raises(cl.ClusterError, match="--cluster"):
            cl.parse_cluster(bad)


def test_no_dask_without_cluster():
    """Without --cluster nothing imports Dask (it is an optional dependency)."""
    code = ("import sys, validation.cli, validation.ground_truth, validation.stress, "
            "validation.bench, validation.cluster as c; "
            "list(c.completed(abs, [-1, 2], progress=False)); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"


def test_reference_on_the_cluster_equals_serial(conn, scene, serial, tmp_path):
    """Some chunks here, the rest on the cluster: the chunks on disk are kept, and the result
    is the serial one bit for bit."""
    part = tmp_path / "tiny_full.partial"
    assert gt.render_ground_truth(scene, SPP, CHUNKS, "full", RES, str(tmp_path),
                                  progress=False, max_chunks=3) is None
    before = {p.name: p.stat().st_mtime_ns for p in part.glob("chunk_*.npz")}
    assert len(before) == 3
    assert gt.render_ground_truth(scene, SPP, CHUNKS, "full", RES, str(tmp_path),
                                  progress=False, max_chunks=5, cluster=conn) is None
    after = {p.name: p.stat().st_mtime_ns for p in part.glob("chunk_*.npz")}
    assert len(after) == 8 and all(after[k] == t for k, t in before.items())
    gt.render_ground_truth(scene, SPP, CHUNKS, "full", RES, str(tmp_path), progress=False,
                           cluster=conn)
    assert not part.exists()
    assert_same_reference(tmp_path, serial)


def test_worker_threads_are_their_share(conn):
    got = [v for _, v, _ in cl.completed(lambda _: __import__("drjit").thread_count(),
                                         [0, 1, 2, 3], conn, progress=False)]
    assert got == [max(1, cl.cores() // 2)] * 4


def test_a_killed_worker_is_survived(conn, scene, serial, tmp_path):
    """SIGKILL to a worker process while it renders a chunk: Dask reruns its task on the
    other worker (and the nanny restarts it); the reference is the serial one."""
    errors = []

    def render():
        try:
            gt.render_ground_truth(scene, SPP, CHUNKS, "full", RES, str(tmp_path),
                                   progress=False, cluster=conn)
        except Exception as exc:        # re-raised below, in the test's thread
            errors.append(exc)
    thread = threading.Thread(target=render)
    thread.start()
    part, victim = tmp_path / "tiny_full.partial", None
    deadline = time.monotonic() + 60
    while victim is None and time.monotonic() < deadline and thread.is_alive():
        busy = [w for w, keys in conn.client.processing().items() if keys]
        if busy and len(list(part.glob("chunk_*.npz"))) >= 1:
            victim = busy[0]
        time.sleep(0.005)
    assert victim is not None, "the run ended before a worker could be killed"
    nanny = next(n for n in conn.local.workers.values() if n.worker_address == victim)
    killed_at = len(list(part.glob("chunk_*.npz")))
    os.kill(nanny.process.process.pid, signal.SIGKILL)
    thread.join(120)
    assert not thread.is_alive() and not errors, errors
    assert killed_at < CHUNKS
    assert_same_reference(tmp_path, serial)
    conn.client.wait_for_workers(2, timeout=60)      # the nanny's restart, for the next tests


def test_stress_records_are_the_serial_ones(conn):
    """Equal to a serial run at the workers' Dr.Jit thread count: at another count the 4th
    case (sigma_t = 3145) differs (relMSE 0.0129 at 2 threads, 0.0022 at 1; README)."""
    import drjit as dr
    threads = dr.thread_count()
    dr.set_thread_count(max(1, cl.cores() // 2))
    try:
        serial = stress.run(4, seed=3, progress=False, steps=64)
    finally:
        dr.set_thread_count(threads)
    spread = stress.run(4, seed=3, progress=False, steps=64, cluster=conn)

    def strip(v):                        # every "seconds" (times) dropped
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items() if k != "seconds"}
        return [strip(x) for x in v] if isinstance(v, list) else v
    assert json.dumps(strip(spread), default=float) == json.dumps(strip(serial), default=float)
    assert serial["cases"] == 4


def test_a_failing_task_fails_the_run_once_with_its_scene(conn, tmp_path):
    bad = tmp_path / "broken.xml"
    bad.write_text("<scene version='3.0.0'><shape type='no_such_shape'/></scene>")
    task = {"scene": str(bad), "scene_sha256": gt.file_sha256(bad), "spp": 4, "chunks": 2,
            "variant": "full", "res": 16, "integrator": "volpath", "crop": None, "seed": 0}
    with distributed.get_task_stream(conn.client) as stream:
        with pytest.raises(cl.TaskFailed, match=r"broken\.xml chunk 0: GroundTruthError: .*"
                                                r"broken\.xml"):
            list(cl.completed(gt.render_chunk, [task], conn, labels=[f"{bad} chunk 0"],
                              progress=False))
    assert len([t for t in stream.data if t["key"].startswith("tasks-")]) == 1


def _worker(address, pythonpath, cwd):
    """``dask worker ADDRESS --nthreads 1`` in ``cwd`` (not the checkout: ``-m`` puts the
    working directory first on sys.path) with ``PYTHONPATH=pythonpath``."""
    return subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                             "--nthreads", "1", "--no-dashboard"], cwd=cwd,
                            env=dict(os.environ, PYTHONPATH=os.pathsep.join(pythonpath)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_workers_of_another_environment_are_refused(tmp_path):
    """A worker running other code (a copy of the project with one line changed) and one
    without Mitsuba (a stand-in package that fails to import): a ClusterError names both."""
    other = tmp_path / "other"
    for pkg in ("epi_scatter", "validation"):
        shutil.copytree(os.path.join(ROOT, pkg), other / pkg,
                        ignore=shutil.ignore_patterns("references", "__pycache__"))
    with open(other / "validation" / "cluster.py", "a") as f:
        f.write("# another version\n")
    missing = tmp_path / "missing"
    (missing / "mitsuba").mkdir(parents=True)
    (missing / "mitsuba" / "__init__.py").write_text(
        "raise ImportError('no Mitsuba on this worker')\n")
    with distributed.LocalCluster(n_workers=0, dashboard_address=":0") as scheduler:
        procs = [_worker(scheduler.scheduler_address, [str(other)], tmp_path),
                 _worker(scheduler.scheduler_address, [str(missing), ROOT], tmp_path)]
        try:
            with distributed.Client(scheduler) as client:
                client.wait_for_workers(2, timeout=60)
            with pytest.raises(cl.ClusterError) as err:
                with cl.connect(scheduler.scheduler_address):
                    pass
        finally:
            for p in procs:
                p.terminate()
            for p in procs:
                p.wait(30)
    msg = str(err.value)
    assert "other project code" in msg and "no Mitsuba on this worker" in msg and "dask worker" in msg
    assert msg.count("tcp://") == 2


def test_bad_cluster_flag_is_a_clear_error(scene, tmp_path, capsys):
    assert gt.main([scene, "--spp", "4", "--chunks", "2", "--res", "16", "--out",
                    str(tmp_path), "--cluster", "local:0"]) == 2
    assert "--cluster 'local:0'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_measure_gives_the_model(conn):
    """``validation.cluster measure`` at toy sizes: both runs identical, every figure of the
    model there (the committed run: reports/cluster.md)."""
    doc = cl.measure(["open_fog"], res=8, noop=20, reference_res=8, conn=conn)
    assert doc["identical"] and doc["serial_s"] > 0 and doc["cluster_s"] > 0
    assert doc["model"]["tasks"] == doc["model"]["renders"] * 32 > 0
    assert 0 < doc["overhead_per_task_s"] < 1 and doc["result_bytes"]["res"] > 8 * 8 * 12
    md = cl.markdown(dict(doc, cluster_start_s=1.0), "cmd")
    assert "Choosing the chunk size" in md and "identical bit for bit" in md


def test_chunks_for():
    assert cl.chunks_for(55.0, 2048, 100, 0.0094) == 32      # 64 chunks: 0.86 s < 0.94 s
    assert cl.chunks_for(55.0, 2048, 100, 0.001) == 64       # the largest divisor <= 100
    assert cl.chunks_for(55.0, 2048, 4, 0.001) == 32         # never under 32
