"""Screenshots for ``reports/reference/quickstart/``: the report page and the MLflow UI, in headless Chromium.

Run from the repository root after ``sdo-run experiments/quickstart.yaml`` and ``sdo-report ...``::

    /work/venv/bin/python reports/reference/quickstart/make_screenshots.py

It needs Debian's ``chromium`` (``apt-get install -y chromium``) and the venv's ``mlflow`` and
``websockets``. It starts ``mlflow ui`` on a free loopback port, drives Chromium through the DevTools
protocol (close the assistant panel, choose the parallel-coordinates metrics, "show diff only", add
run-list columns, expand the parent runs), writes

* ``screenshot_report.png``      the whole ``index.html`` page,
* ``screenshot_mlflow.png``      the compare view of the formal stage's child runs (baseline vs sdo),
* ``screenshot_mlflow_runs.png`` the experiment's run list (parents expanded, eval columns),

and stops the server. The UI clicks go by visible labels of MLflow 3.18; another MLflow version may
need other labels.
"""
from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

import websockets

HERE = Path(__file__).resolve().parent
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--hide-scrollbars"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Page:
    """The few DevTools-protocol calls we need, over one websocket."""

    def __init__(self, ws):
        self.ws, self.n = ws, 0

    async def call(self, method, **params):
        self.n += 1
        i = self.n
        await self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            m = json.loads(await self.ws.recv())
            if m.get("id") == i:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})

    async def js(self, expr):
        r = await self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"page script failed: {str(r['exceptionDetails'])[:300]}")
        return r["result"].get("value")

    async def size(self, w, h):
        await self.call("Emulation.setDeviceMetricsOverride", width=w, height=h, deviceScaleFactor=1, mobile=False)

    async def click(self, x, y):
        for t in ("mousePressed", "mouseReleased"):
            await self.call("Input.dispatchMouseEvent", type=t, x=x, y=y, button="left", clickCount=1)

    async def key(self, key, vk):
        for t in ("keyDown", "keyUp"):
            await self.call("Input.dispatchKeyEvent", type=t, key=key, code=key, windowsVirtualKeyCode=vk)

    async def type(self, text):
        await self.call("Input.insertText", text=text)

    async def shot(self, path: Path, w: int, h: int):
        await self.size(w, h)
        await asyncio.sleep(2)
        r = await self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
        tmp = path.with_suffix(".tmp.png")
        tmp.write_bytes(base64.b64decode(r["data"]))
        os.replace(tmp, path)
        print(f"wrote {path} ({w}x{h})")

    async def click_label(self, sel, label, optional=False):
        """Click the first ``sel`` element whose aria-label or text is ``label``."""
        xy = await self.js(f"""(() => {{ const el = Array.from(document.querySelectorAll({sel!r})).find(e =>
            (e.getAttribute('aria-label') || '') === {label!r} || e.innerText.trim() === {label!r});
            if (!el) return null; el.scrollIntoView({{block: 'center'}}); const r = el.getBoundingClientRect();
            return [r.x + r.width / 2, r.y + r.height / 2]; }})()""")
        if xy is None:
            if optional:
                return
            raise RuntimeError(f"MLflow UI: no {sel} labelled {label!r} on the page")
        await self.click(*xy)
        await asyncio.sleep(1.0)


async def with_page(port: int, fn):
    udd = tempfile.mkdtemp(prefix="sdo-chromium-")
    p = subprocess.Popen(["chromium", *FLAGS, f"--user-data-dir={udd}", f"--remote-debugging-port={port}",
                          "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(150):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list"))
                break
            except OSError:
                time.sleep(0.2)
        else:
            raise RuntimeError("chromium: DevTools endpoint did not come up")
        ws_url = next(t for t in tabs if t["type"] == "page")["webSocketDebuggerUrl"]
        async with websockets.connect(ws_url, max_size=2 ** 28) as ws:
            pg = Page(ws)
            await pg.call("Page.enable")
            await fn(pg)
    finally:
        p.terminate()
        p.wait(10)
        shutil.rmtree(udd, ignore_errors=True)


def crop_bottom(path: Path, height: int | None = None):
    """Trim trailing white rows (or cut at ``height``)."""
    import numpy as np
    from PIL import Image
    im = Image.open(path).convert("RGB")
    if height is None:
        a = np.asarray(im)
        rows = np.where((a < 250).any(axis=(1, 2)))[0]
        height = int(rows.max()) + 40 if rows.size else im.height
    im.crop((0, 0, im.width, min(height, im.height))).save(path, optimize=True)


async def shot_report(pg: Page, out: Path):
    await pg.size(1400, 1000)
    await pg.call("Page.navigate", url=(HERE / "index.html").as_uri())
    await asyncio.sleep(3)
    h = int(await pg.js("document.documentElement.scrollHeight"))
    await pg.shot(out, 1400, h + 20)


async def shot_compare(pg: Page, url: str, out: Path, wait: float):
    W = 2000
    await pg.size(W, 1400)
    await pg.call("Page.navigate", url=url)
    await asyncio.sleep(wait)
    await pg.click_label("button", "Close", optional=True)  # the assistant side panel, if open
    # parallel coordinates: replace the default metric with the two evaluation metrics
    # the two selectors of the parallel-coordinates panel: Parameters (first), Metrics (second)
    boxes = await pg.js("Array.from(document.querySelectorAll('input')).filter(e => e.className.includes('select-selection-search-input')).map(e => e.id)")
    if len(boxes) < 2:
        raise RuntimeError("MLflow compare view: no Metrics selector in the parallel-coordinates panel")
    metrics_box = boxes[1]
    current = await pg.js("""Array.from(document.querySelectorAll('.du-bois-light-select-selection-item')).map(e => e.innerText.trim())""")
    wanted = ["result.eval_return", "result.eval_episode_length"]
    toggles = [m for m in current if m not in wanted and m not in ("condition", "seed")] + [m for m in wanted if m not in current]
    for t in toggles:
        xy = await pg.js(f"(() => {{ const e = document.getElementById({metrics_box!r}); e.scrollIntoView({{block: 'center'}}); const r = e.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; }})()")
        await pg.click(*xy)
        await asyncio.sleep(0.8)
        await pg.type(t)
        await asyncio.sleep(1.0)
        await pg.key("Enter", 13)
        await asyncio.sleep(1.0)
    await pg.key("Escape", 27)
    await pg.click_label("button,[role=switch]", "Parameters - Show diff only")
    await pg.click_label("button,[role=switch]", "Metrics - Show diff only")
    await pg.size(W, 1900)
    await pg.js("window.scrollTo(0, 0); document.querySelectorAll('*').forEach(e => { if (e.scrollTop) e.scrollTop = 0; })")
    await asyncio.sleep(2)
    # cut just above the Artifacts section
    cut = await pg.js("""(() => { const a = Array.from(document.querySelectorAll('button,[role=button]')).find(b => b.innerText.trim() === 'Artifacts');
        return a ? Math.round(a.getBoundingClientRect().y) - 12 : null; })()""")
    await pg.shot(out, W, 1900)
    crop_bottom(out, cut)


COLUMN_LABEL = """(txt) => { const inp = Array.from(document.querySelectorAll('input')).find(e => e.placeholder === 'Search columns');
  const ir = inp.getBoundingClientRect();
  const els = Array.from(document.querySelectorAll('*')).filter(e => e.textContent && e.textContent.trim() === txt
      && Array.from(e.parentElement.childNodes).every(n => n === e || !n.textContent.trim()))
    .filter(e => { const r = e.getBoundingClientRect(); return r.width > 0 && r.x > ir.x - 60 && r.y > ir.y + 5 && r.y < ir.y + 400; });
  const el = els[0]; if (!el) return null; const r = el.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; }"""


async def toggle_column(pg: Page, search: str, label: str):
    xy = await pg.js("(() => { const i = Array.from(document.querySelectorAll('input')).find(e => e.placeholder === 'Search columns'); i.select(); const r = i.getBoundingClientRect(); return [r.x + 20, r.y + r.height / 2]; })()")
    await pg.click(*xy)
    await pg.js("Array.from(document.querySelectorAll('input')).find(e => e.placeholder === 'Search columns').select()")
    await pg.type(search)
    await asyncio.sleep(1.2)
    xy = await pg.js(f"({COLUMN_LABEL})({label!r})")
    if xy is None:
        raise RuntimeError(f"MLflow run list: no column {label!r} in the Columns menu")
    await pg.click(*xy)
    await asyncio.sleep(1.0)


async def shot_runs(pg: Page, url: str, out: Path, wait: float):
    W = 2000
    await pg.size(W, 1400)
    await pg.call("Page.navigate", url=url)
    await asyncio.sleep(wait)
    await pg.click_label("button", "Close", optional=True)
    await pg.click_label("button", "Columns")
    headers = lambda: pg.js("Array.from(document.querySelectorAll('.ag-header-cell')).map(c => c.textContent.trim())")  # noqa: E731
    want = {"Dataset": False, "Source": False, "Models": False, "condition": True, "seed": True,
            "result.eval_return": True, "result.eval_episode_length": True}
    for label, show in want.items():
        if (label in await headers()) != show:
            await toggle_column(pg, label, label)
    for label in await headers():  # anything the UI added on its own that we did not ask for
        if label.startswith(("sdo.", "calibration.")):
            await toggle_column(pg, label, label)
    await pg.key("Escape", 27)
    await asyncio.sleep(1)
    for _ in range(12):  # expand every parent run (the +/- button in the run-name cell)
        xy = await pg.js("""(() => { const b = Array.from(document.querySelectorAll('button')).find(b => !b.innerText.trim()
              && !b.getAttribute('aria-label') && !b.dataset.sdoDone && b.closest('[role=row]') && b.querySelector('svg')
              && b.getBoundingClientRect().x > 250 && b.getBoundingClientRect().x < 400);
            if (!b) return null; b.dataset.sdoDone = '1'; const r = b.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()""")
        if xy is None:
            break
        await pg.click(*xy)
        await asyncio.sleep(1.5)
    await pg.click(1700, 1250)  # move focus off the grid
    await asyncio.sleep(2)
    bottom = await pg.js("""Math.max(...Array.from(document.querySelectorAll('[role=row]')).map(r => r.getBoundingClientRect().bottom))""")
    await pg.shot(out, W, 1400)
    crop_bottom(out, int(bottom) + 30)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", default="mlflow.db", help="MLflow sqlite file (default ./mlflow.db)")
    ap.add_argument("--experiment", default="quickstart")
    ap.add_argument("--wait", type=float, default=12.0, help="seconds for the MLflow single-page app to render")
    a = ap.parse_args(argv)
    if not shutil.which("chromium"):
        print("make_screenshots: chromium not found (apt-get install -y chromium)", file=sys.stderr)
        return 2
    if not Path(a.db).is_file():
        print(f"make_screenshots: {a.db}: no such MLflow store (run sdo-run first)", file=sys.stderr)
        return 2
    from mlflow.tracking import MlflowClient
    uri = f"sqlite:///{Path(a.db).resolve()}"
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(a.experiment)
    if exp is None:
        print(f"make_screenshots: {a.db}: no experiment {a.experiment!r}", file=sys.stderr)
        return 2
    formal = client.search_runs([exp.experiment_id], "tags.`sdo.stage` = 'formal' and tags.`sdo.role` = 'run'",
                                order_by=["tags.`sdo.condition` ASC", "tags.`sdo.seed` ASC"])
    if not formal:
        print(f"make_screenshots: {a.db}: no formal-stage runs in {a.experiment!r}", file=sys.stderr)
        return 2
    port = free_port()
    mlflow_bin = str(Path(sys.executable).with_name("mlflow"))
    log = open(tempfile.mktemp(prefix="mlflow-ui-", suffix=".log"), "w")
    srv = subprocess.Popen([mlflow_bin, "ui", "--backend-store-uri", uri, "--host", "127.0.0.1", "--port", str(port)],
                           stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        for _ in range(120):
            try:
                if urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2).status == 200:
                    break
            except OSError:
                time.sleep(1)
        else:
            raise RuntimeError(f"mlflow ui did not answer on port {port} (log: {log.name})")
        ids = urllib.parse.quote(json.dumps([r.info.run_id for r in formal]), safe="")
        exps = urllib.parse.quote(json.dumps([exp.experiment_id]), safe="")
        base = f"http://127.0.0.1:{port}/#"

        async def go(pg):
            await shot_report(pg, HERE / "screenshot_report.png")
            crop_bottom(HERE / "screenshot_report.png")
            await shot_compare(pg, f"{base}/compare-runs?runs={ids}&experiments={exps}",
                               HERE / "screenshot_mlflow.png", a.wait)
            await shot_runs(pg, f"{base}/experiments/{exp.experiment_id}/runs", HERE / "screenshot_mlflow_runs.png", a.wait)

        asyncio.run(with_page(free_port(), go))
    finally:
        os.killpg(srv.pid, 15)
        srv.wait(20)
        log.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
