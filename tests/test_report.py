"""The HTML accuracy report: pure helpers on known values, one small report (32x32 renders)
with failing, hostile and good scenes, and that report loaded in headless Chromium."""
from __future__ import annotations

import base64
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest

from validation import report
from validation.accuracy import ROOT

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium")
                                        else None)
ARTIFACTS = Path(ROOT) / "out" / "test-artifacts"
EVIL = '<script>window.__pwned=1</script> "quoted" &amp;'
RES = "32"


# ------------------------------------------------------------------------------ helpers
def test_tonemap_known_values():
    img = np.array([[[0.0, 0.5, 2.0], [4.0, 8.0, 0.0031308 * 2.0]]])
    t = report.tonemap(img, scale=2.0)
    assert t.dtype == np.uint8
    np.testing.assert_array_equal(t[0, 0], [0, 137, 255])      # sRGB(0.25) = 0.5371
    np.testing.assert_array_equal(report.tonemap(img, 2.0, stops=-2)[0, 1, :2], [188, 255])
    assert t[0, 1, 2] == round(12.92 * 0.0031308 * 255)


def test_signed_relative_error_formula():
    ref = np.ones((4, 4, 3))
    ref[0, 0] = 0.0
    test = ref * 1.1
    test[0, 1] = 0.5
    err = report.signed_relative_error(ref, test)
    s = 1.0                                                     # 99th percentile of ref
    assert err[1, 1] == pytest.approx(0.1 / (1 + 0.01 * s))
    assert err[0, 1] == pytest.approx(-0.5 / (1 + 0.01 * s))
    assert err[0, 0] == 0.0                                     # 0 -> 0: no error
    test[0, 0] = 0.02
    assert report.signed_relative_error(ref, test)[0, 0] == pytest.approx(0.02 / (0.01 * s))


def test_nice_ceil():
    assert [report._nice_ceil(x) for x in (0.7, 1.0, 1.3, 3e-5, 0.05)] == [1.0, 1.0, 2.0, 5e-5, 0.05]


def _entry(scene, relmse, flip=0.001, status="ok"):
    m = {"relmse": relmse, "flip": flip}
    e = {"scene": scene, "status": status, "thresholds": {"relmse": 1e-4, "flip": 0.02}}
    if status == "ok":
        e.update(metrics={"inscatter": dict(m), "full": dict(m)},
                 **{"pass": relmse <= 1e-4 and flip <= 0.02})
    return e


def test_summary_worst_and_failed():
    s = report.summary([_entry("a", 5e-5), _entry("b", 2e-4), _entry("c", 0, status="failed")])
    assert (s["rendered"], s["passed"], s["failed"], s["over_threshold"]) == (2, 1, ["c"], ["b"])
    assert (s["worst"]["scene"], s["worst"]["metric"]) == ("b", "relmse")
    assert s["worst"]["ratio"] == pytest.approx(2.0)


def test_regressions():
    old = {"scenes": [_entry("a", 5e-5), _entry("b", 1e-5), _entry("c", 1e-5), _entry("d", 1e-5)]}
    new = [_entry("a", 5.2e-5), _entry("b", 2e-4), _entry("c", 0, status="failed"),
           _entry("e", 1.0)]
    r = report.regressions(old, new)
    assert "b: passed before, misses its thresholds now" in r
    assert "b: relmse (full) 1e-05 -> 0.0002" in r
    assert "c: rendered before, failed now" in r
    assert not any(x.startswith(("a:", "e:", "d:")) for x in r)   # within 10 %, new, absent
    assert report.regressions(None, new) == []


# ------------------------------------------------------------------------------ one report
def _hostile_scene(folder: Path) -> Path:
    """spot_window copied under a name with quotes and angle brackets, metadata with a script."""
    xml = folder / 'evil"<b>x.xml'
    shutil.copyfile(Path(ROOT) / "mitsuba_scenes" / "spot_window.xml", xml)
    meta = json.loads((Path(ROOT) / "mitsuba_scenes" / "spot_window.json").read_text())
    meta.update(name=EVIL, description="desc " + EVIL)
    xml.with_suffix(".json").write_text(json.dumps(meta))
    return xml


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A report over a good scene, a hostile one, a missing one and a broken XML, written over a
    fake previous report (so that the regression check and the replacement are exercised)."""
    tmp = tmp_path_factory.mktemp("report")
    evil = _hostile_scene(tmp)
    broken = tmp / "broken.xml"
    broken.write_text("<scene version='3.0.0'><shape type='no_such_plugin'/></scene>")
    out = tmp / "out"
    out.mkdir()
    prev = {"date": "before", "provenance": {"commit": "abc"},
            "scenes": [_entry("spot_window", 1e-12, 1e-9)]}
    (out / "results.json").write_text(json.dumps(prev))
    (out / "stale.png").write_bytes(b"old")
    rc = report.main(["--scenes", "spot_window", str(evil), "no_such_scene", str(broken),
                      "--res", RES, "--compute-missing", "-o", str(out)])
    doc = json.loads((out / "results.json").read_text())
    return {"rc": rc, "out": out, "doc": doc, "html": (out / "index.html").read_text()}


def test_report_marks_failed_scenes_and_exits_1(built):
    st = {e["scene"]: e for e in built["doc"]["scenes"]}
    assert built["rc"] == 1
    assert st["spot_window"]["status"] == "ok" and st['evil"<b>x']["status"] == "ok"
    assert st["no_such_scene"]["status"] == "failed"
    assert "finding the scene" in st["no_such_scene"]["error"]
    assert "not found" in st["no_such_scene"]["error"]
    assert st["broken"]["status"] == "failed" and st["broken"]["error"].startswith("loading ")
    assert built["doc"]["summary"]["failed"] == ["no_such_scene", "broken"]
    assert built["html"].count("<b>FAILED</b>") == 2


def test_report_replaced_and_regressions_found(built):
    assert not (built["out"] / "stale.png").exists()
    regs = built["doc"]["regressions"]
    assert any(r.startswith("spot_window: relmse (full) 1e-12 -> ") for r in regs), regs
    assert "spot_window: relmse (full) 1e-12" in built["html"]
    assert not any(p.name.startswith(".report-") for p in built["out"].parent.iterdir())


def test_report_metrics_all_registered(built):
    from validation.metrics import METRICS
    e = next(e for e in built["doc"]["scenes"] if e["scene"] == "spot_window")
    for term in report.TERMS:
        assert set(e["metrics"][term]) == set(METRICS)
        assert e["metrics"][term]["ztest_pass_rate"] is None       # pixel centres: no volpath
        assert e["metrics"][term]["relmse"] <= e["thresholds"]["relmse"]
    assert set(e["images"]["stages"]) == {"depth", "rectified", "minmax", "tables", "intervals"}


def test_report_escapes_scene_strings(built):
    page = built["html"]
    assert "<script>window.__pwned" not in page
    assert 'evil"<b>x' not in page and "<b>x" not in page
    assert report.esc(EVIL) in page and report.esc("desc " + EVIL) in page
    assert page.count("<script>") == 1                              # the page's own script


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs = []

    def handle_starttag(self, tag, attrs):
        self.refs += [v for k, v in attrs if k in ("src", "href") and v is not None]


def test_report_refers_only_to_own_files(built):
    p = _Refs()
    p.feed(built["html"])
    assert p.refs
    flips = [v for v in p.refs if v.endswith("_ref_ev0.png")]
    for ref in p.refs:
        if ref.startswith("#"):
            continue
        assert not urlparse(ref).scheme and not os.path.isabs(ref), ref
        path = os.path.normpath(os.path.join(built["out"], unquote(ref)))
        assert path.startswith(str(built["out"]) + os.sep) and os.path.isfile(path), ref
    for ref in flips:     # every exposure the page's script can ask for exists
        for which in ("ref", "ours"):
            for ev in report.EXPOSURES:
                name = ref.replace("_ref_ev0.png", f"_{which}_ev{ev}.png")
                assert (built["out"] / name).is_file(), name


def test_missing_reference_marks_scene_failed(tmp_path):
    doc = report.generate(["spot_window"], tmp_path / "r", res=20, compute_missing=False,
                          exr=False, reports_dir=str(tmp_path))
    e = doc["scenes"][0]
    assert e["status"] == "failed" and "no committed oracle reference" in e["error"]
    assert "20x20" in e["error"]
    assert "not run" in (tmp_path / "r" / "index.html").read_text()   # no bench files there


def test_bench_files_are_copied_and_shown(tmp_path):
    reports = tmp_path / "reports"
    (reports / "bench").mkdir(parents=True)
    ratios = {"open_fog": {"inscatter": {"raymarch 64": {
        "0.0001": {"status": "interpolated", "ratio": 2.5},
        "0.001": {"status": "out", "bound": {"ratio_at_least": 3.0, "why": "<b>edge</b>"}}}}}}
    (reports / "bench" / "bench.json").write_text(json.dumps({"ratios": ratios}))
    (reports / "bench" / "bench.md").write_text("# Run time <i>x</i>\n")
    (reports / "bench_frame_512.json").write_text(json.dumps(
        {"stages_ms": {"total": {"median": 266.6, "min": 265.0, "max": 270.7}}}))
    report._plt().imsave(reports / "bench" / "open_fog.png", np.zeros((4, 4, 3)))
    folder = tmp_path / "r"
    folder.mkdir()
    items = report.collect_bench(str(reports), str(folder))
    assert [i["file"] for i in items] == ["bench/bench_bench.json", "bench/bench_bench.md",
                                          "bench/bench_open_fog.png", "bench/bench_frame_512.json"]
    assert all((folder / i["file"]).is_file() for i in items)
    page = report._bench_html(items)
    assert "<td>2.5x</td>" in page and "out of range (&gt;= 3x: &lt;b&gt;edge&lt;/b&gt;)" in page
    assert "# Run time &lt;i&gt;x&lt;/i&gt;" in page and 'src="bench/bench_open_fog.png"' in page
    assert "<td>266.6</td>" in page and "not run" not in page
    page = report._bench_html([i for i in items if "frame" in i["file"]])
    assert "sweep (reports/bench/" in page and "not run" in page


def test_refuses_to_replace_a_folder_that_is_not_a_report(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("x")
    assert report.main(["--scenes", "spot_window", "-o", str(tmp_path)]) == 2
    assert "not a report" in capsys.readouterr().err
    assert (tmp_path / "keep.txt").read_text() == "x"


# ------------------------------------------------------------------------------ Chromium
class Chromium:
    """Headless Chromium driven over the DevTools protocol on a pipe (--remote-debugging-pipe:
    JSON messages separated by NUL, commands on fd 3, replies and events on fd 4)."""

    FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--remote-debugging-pipe")

    def __init__(self, binary):
        self.profile = tempfile.mkdtemp(prefix="chromium-")
        cmd_r, self._cmd_w = os.pipe()
        self._out_r, out_w = os.pipe()

        def child_fds():                    # the pipe ends become the child's fds 3 and 4
            a, b = os.dup(cmd_r), os.dup(out_w)
            os.dup2(a, 3)
            os.dup2(b, 4)
        self.proc = subprocess.Popen([binary, *self.FLAGS, f"--user-data-dir={self.profile}",
                                      "about:blank"], preexec_fn=child_fds, pass_fds=(3, 4),
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(cmd_r)
        os.close(out_w)
        self._buf, self._id, self.events = b"", 0, []
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.call(f"{domain}.enable", session=True)

    def _recv(self, deadline):
        while b"\0" not in self._buf:
            if not select.select([self._out_r], [], [], max(0.0, deadline - time.monotonic()))[0]:
                raise TimeoutError("chromium did not answer")
            chunk = os.read(self._out_r, 1 << 16)
            if not chunk:
                raise RuntimeError("chromium closed its DevTools pipe")
            self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method, session=False, timeout=30.0, **params):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            m = self._recv(deadline)
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m["result"]
            self.events.append(m)

    def wait_event(self, method, timeout=30.0):
        deadline = time.monotonic() + timeout
        while not any(e.get("method") == method for e in self.events):
            self.events.append(self._recv(deadline))

    def js(self, expression):
        r = self.call("Runtime.evaluate", session=True, expression=expression,
                      returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def close(self):
        try:
            self.call("Browser.close", timeout=5)
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        os.close(self._cmd_w)
        os.close(self._out_r)
        shutil.rmtree(self.profile, ignore_errors=True)


@pytest.fixture(scope="module")
def browser(built):
    if CHROMIUM is None:
        pytest.skip("chromium not installed (scripts/install_chromium.sh, run by make setup, "
                    "installs Debian's chromium; it needs root and apt)")
    b = Chromium(CHROMIUM)
    b.call("Emulation.setDeviceMetricsOverride", session=True, width=1400, height=900,
           deviceScaleFactor=1, mobile=False)
    b.call("Page.navigate", session=True, url=(built["out"] / "index.html").as_uri())
    b.wait_event("Page.loadEventFired")
    yield b
    b.close()


ALL_IMAGES = "[...document.images].map(i => [i.getAttribute('src'), i.complete, i.naturalWidth])"


def test_chromium_page_loads_every_image_without_errors(built, browser):
    images = browser.js(ALL_IMAGES)
    assert len(images) > 20
    assert [i for i in images if not (i[1] and i[2] > 0)] == []
    # the flip-book: flip to ours, change the exposure, the new image loads
    browser.js("(() => {const b = document.querySelector('.flip'); b.querySelector('button').click();"
               "const r = b.querySelector('input'); r.value = '-2';"
               "r.dispatchEvent(new Event('input')); })()")
    src = browser.js("new Promise(ok => { const i = document.querySelector('.flip img');"
                     "const done = () => ok([i.getAttribute('src'), i.naturalWidth]);"
                     "i.complete ? done() : i.addEventListener('load', done); })")
    assert src[0].endswith("_ours_ev-2.png") and src[1] > 0
    bad = [e for e in browser.events
           if e.get("method") == "Runtime.exceptionThrown"
           or (e.get("method") == "Runtime.consoleAPICalled" and e["params"]["type"] in ("error", "assert"))
           or (e.get("method") == "Log.entryAdded" and e["params"]["entry"]["level"] == "error")]
    assert bad == []
    root = built["out"].as_uri() + "/"
    urls = [e["params"]["request"]["url"] for e in browser.events
            if e.get("method") == "Network.requestWillBeSent"]
    assert urls and all(u.startswith(root) for u in urls), [u for u in urls if not u.startswith(root)]
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    size = browser.call("Page.getLayoutMetrics", session=True)["cssContentSize"]
    shot = browser.call("Page.captureScreenshot", session=True, format="png",
                        captureBeyondViewport=True,
                        clip={"x": 0, "y": 0, "width": size["width"],
                              "height": min(size["height"], 16000), "scale": 1})
    (ARTIFACTS / "report.png").write_bytes(base64.b64decode(shot["data"]))
    assert (ARTIFACTS / "report.png").stat().st_size > 10_000


def test_chromium_tables_hold_the_json_numbers(built, browser):
    cells = browser.js("[...document.querySelectorAll('table.metrics td[data-metric]')].map(td =>"
                       "[td.closest('table').dataset.scene, td.dataset.term, td.dataset.metric,"
                       " td.textContent, td.className])")
    ok = [e for e in built["doc"]["scenes"] if e["status"] == "ok"]
    want = {(e["scene"], t, m): v for e in ok for t, ms in e["metrics"].items() for m, v in ms.items()}
    assert {tuple(c[:3]) for c in cells} == set(want)
    for scene, term, metric, text, cls in cells:
        v = want[scene, term, metric]
        assert text == ("n/a" if v is None else f"{v:.4g}")
        lim = next(e for e in ok if e["scene"] == scene)["thresholds"].get(metric)
        if lim is not None:
            assert cls == ("pass" if v <= lim else "fail")


def test_chromium_hostile_strings_are_text_and_do_not_run(browser):
    assert browser.js("typeof window.__pwned") == "undefined"
    text = browser.js("document.body.innerText")
    assert EVIL in text and "desc " + EVIL in text and 'evil"<b>x' in text


def test_cli_report_and_demo(tmp_path, capsys):
    from validation import cli
    out = tmp_path / "r"
    assert cli.main(["report", "--scenes", "no_such_scene", "-o", str(out)]) == 1
    doc = json.loads((out / "results.json").read_text())
    assert doc["command"] == f"epi-scatter report --scenes no_such_scene -o {out}"
    assert "FAILED: no_such_scene" in capsys.readouterr().out
    status = cli.main(["demo", "spot_window", "--res", "16", "--out", str(tmp_path / "demo")])
    assert f"report: {tmp_path / 'demo' / 'report' / 'index.html'}" in capsys.readouterr().out
    doc = json.loads((tmp_path / "demo" / "report" / "results.json").read_text())
    assert [e["status"] for e in doc["scenes"]] == ["ok"]
    assert status == (0 if doc["scenes"][0]["pass"] else 1)     # 1: thresholds missed
