"""The rollout viewer (``ravla report view``), driven in a real headless Chromium: a tiny compose of
the toy reacher on a zarr store (two trials, the expert, vanilla, RA-VLA and replay), its page
opened from disk, clicked and scrubbed. Screenshots go to ``$RAVLA_ARTIFACTS`` (else the test's
temporary directory); nothing compares them."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest

from ravla.evaluate.viewer import write_view
from ravla.testing import ToyEmbodiment, as_kind, tiny_spec
from ravla.testing.compose import EMBODIMENT

CHROMIUM, DRIVER = (
    shutil.which("chromium") or "/usr/bin/chromium",
    shutil.which("chromedriver") or "/usr/bin/chromedriver",
)
METHODS = [
    {"name": "vanilla", "grounding": {"kind": "none"}},
    {"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 2}},
    {"name": "replay", "grounding": {"kind": "replay"}},
]
TRIALS, KEPT = 3, 2

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """An evaluated store on disk (zarr): every stage of a tiny compose, about 20 s."""
    import torch

    from ravla.runner import compose

    root = tmp_path_factory.mktemp("viewer-store")
    threads = torch.get_num_threads()
    try:
        with as_kind("embodiments", ToyEmbodiment, EMBODIMENT):
            spec = tiny_spec(
                methods=METHODS,
                store={"kind": "zarr", "root": str(root)},
                evaluate={
                    "trials_per_task": TRIALS,
                    "keep_rollouts": KEPT,
                    "sctx_samples": 4,
                    "latency_runs": 0,
                    "videos": True,
                    "max_steps": 24,
                    "threads": 1,
                    "expert_reference": True,
                },
            )
            compose(spec, embodiment=ToyEmbodiment())
    finally:
        torch.set_num_threads(threads)
    return root / spec.name


@pytest.fixture(scope="module")
def page(store):
    return write_view(store, buffer="context")


@pytest.fixture(scope="module")
def browser():
    if not (Path(CHROMIUM).is_file() and Path(DRIVER).is_file()):
        # the test install brings them: their absence is a broken set-up, never a pass
        pytest.fail("chromium and chromium-driver are not installed (scripts/setup.sh --test installs them)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    profile = tempfile.mkdtemp(prefix="ravla-chromium-")
    for arg in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={profile}",
        "--window-size=1500,1100",
    ):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _open(browser, index, fragment=""):
    browser.get(Path(index).resolve().as_uri() + fragment)
    browser.execute_script("return document.readyState")
    return browser


def _errors(browser):
    return [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]


def _shot(browser, name, tmp_path):
    out = Path(os.environ.get("RAVLA_ARTIFACTS") or tmp_path)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"viewer-{name}.png"
    assert browser.save_screenshot(str(path)) and path.stat().st_size > 0
    return path


def _results(store):
    return json.loads((store / "report" / "results.json").read_text())["evaluation"]


def _record(store, method, task, seed):
    with np.load(store / "evaluate" / "videos" / f"rollout__{method}__{task}__{seed}.npz") as z:
        return z["frames"], json.loads(z["record"].tobytes())


def test_evaluate_keeps_the_first_seeds_of_every_method_for_the_viewer(store):
    ev = _results(store)
    seeds = ev["seeds"]["reach-up"]
    for name, m in ev["methods"].items():
        kept = m["rollouts"]
        assert [r["seed"] for r in kept] == seeds[:KEPT], name  # the same seeds for every method, bounded
        for r in kept:
            frames, record = _record(store, name, r["task"], r["seed"])
            trial = next(t for t in m["trials"] if t["seed"] == r["seed"])
            assert record["steps"] == trial["steps"] and len(record["chunks"]) == trial["chunks"]
            assert len(frames) == r["frames"] > 1 and r["bytes"] > 0
            assert sum(c["executed"] for c in record["chunks"]) == trial["steps"]
    ra = _record(store, "ra-vla", "reach-up", seeds[0])[1]["chunks"]
    assert all(len(c["segments"]) == 2 and len(c["deviation"]) == c["executed"] for c in ra)
    assert "segments" not in _record(store, "vanilla", "reach-up", seeds[0])[1]["chunks"][0]


def test_the_report_links_the_viewer(store):
    report = (store / "report" / "report.md").read_text()
    assert "[view/index.html](view/index.html)" in report
    assert (store / "report" / "view" / "index.html").is_file()


def test_making_the_page_again_leaves_every_stage_output_as_its_manifest_lists_it(page, store):
    """The report stage's own page (report/view) is one of its outputs; ``ravla report view`` writes
    beside it, so a page made again, with a buffer, does not pass for a damaged report."""
    assert Path(page["index"]) == store / "view" / "index.html"
    ok = subprocess.run(
        [sys.executable, "-m", "ravla.cli", "buffer", "verify", str(store)], capture_output=True, text=True, timeout=300
    )
    assert ok.returncode == 0, ok.stdout[-2000:] + ok.stderr[-2000:]


def test_the_page_loads_from_disk_without_console_errors(browser, page, tmp_path):
    _open(browser, page["index"])
    assert browser.find_element("id", "results")
    assert _errors(browser) == []
    _shot(browser, "index", tmp_path)


def test_the_index_table_counts_equal_results_json(browser, page, store):
    ev = _results(store)
    _open(browser, page["index"])
    cells = browser.find_elements("css selector", "table#results .cell")
    got = {(c.get_attribute("data-method"), c.get_attribute("data-task")): c for c in cells}
    want = {(m, t): ev["methods"][m]["rates"]["tasks"][t]["success"] for m in ev["methods"] for t in ev["held_out"]}
    assert set(got) == set(want)
    for key, c in want.items():
        assert int(got[key].get_attribute("data-successes")) == c["successes"], key
        assert int(got[key].get_attribute("data-trials")) == c["trials"] == TRIALS, key
        assert got[key].text.startswith(f"{c['successes']}/{c['trials']} "), key


def test_the_filters_show_only_the_rollouts_asked_for(browser, page, store):
    from selenium.webdriver.support.ui import Select

    ev = _results(store)
    _open(browser, page["index"])
    Select(browser.find_element("id", "f-outcome")).select_by_value("success")
    Select(browser.find_element("id", "f-method")).select_by_value("expert")
    shown = [r for r in browser.find_elements("css selector", "table#rollouts tr[data-task]") if r.is_displayed()]
    want = [r for r in ev["methods"]["expert"]["rollouts"] if r["success"]]
    assert want and len(shown) == len(want)
    assert {(r.get_attribute("data-method"), r.get_attribute("data-outcome")) for r in shown} == {("expert", "success")}


def test_clicking_a_cell_opens_that_rollout(browser, page, store):
    seed = _results(store)["seeds"]["reach-up"][0]
    _open(browser, page["index"])
    browser.find_element("css selector", 'a.cell[data-method="ra-vla"][data-task="reach-up"]').click()
    assert unquote(urlparse(browser.current_url).fragment) == f"/rollout/reach-up/{seed}/ra-vla"
    assert browser.find_element("tag name", "h1").text == f"reach-up · seed {seed}"
    focus = browser.find_element("css selector", ".col.focus")
    assert focus.get_attribute("data-method") == "ra-vla"
    shown = {c.get_attribute("data-method") for c in browser.find_elements("css selector", ".col")}
    assert shown == {"expert", "vanilla", "ra-vla", "replay"}  # the methods side by side on that seed
    assert _errors(browser) == []


def test_the_scrubber_at_chunk_c_shows_the_segments_recorded_for_chunk_c(browser, page, store, tmp_path):
    seed = _results(store)["seeds"]["reach-up"][1]
    chunks = _record(store, "ra-vla", "reach-up", seed)[1]["chunks"]
    assert len(chunks) >= 2
    _open(browser, page["index"], f"#/rollout/reach-up/{seed}/ra-vla")
    for c in reversed(range(len(chunks))):  # backwards, so no chunk is shown merely because it came first
        browser.execute_script(
            "const s = document.getElementById('scrub'); s.value = arguments[0];s.dispatchEvent(new Event('input'));",
            chunks[c]["step"],
        )
        ids = browser.find_element("css selector", '.col[data-method="ra-vla"] .seg-ids').get_attribute("data-ids")
        assert ids == ",".join(str(r) for r in chunks[c]["segments"] if r >= 0), c
        strips = browser.find_elements("css selector", '.col[data-method="ra-vla"] .seg')
        assert [int(s.get_attribute("data-row")) for s in strips] == chunks[c]["segments"]
    assert _errors(browser) == []
    _shot(browser, "rollout", tmp_path)


def test_a_method_without_context_says_so(browser, page, store):
    seed = _results(store)["seeds"]["reach-up"][0]
    _open(browser, page["index"], f"#/rollout/reach-up/{seed}/vanilla")
    for method in ("vanilla", "expert"):
        col = browser.find_element("css selector", f'.col[data-method="{method}"]')
        assert "retrieves no context" in col.find_element("css selector", ".no-context").text
        assert col.find_elements("css selector", ".seg-ids") == []
    assert _errors(browser) == []


def test_every_image_the_page_references_exists(browser, page, store):
    index = Path(page["index"])
    html = index.read_text()
    data = json.loads(html.split('<script type="application/json" id=data>', 1)[1].split("</script>", 1)[0])
    sprites = [r["sprite"] for r in data["rollouts"] if r["sprite"]]
    sprites += [e["sprite"] for e in data["episodes"].values() if e["sprite"]]
    assert sprites and len(data["rollouts"]) == 4 * KEPT
    for sp in sprites:
        assert (index.parent / sp["src"]).is_file(), sp["src"]
    # and the browser loads each one as an image of the size the page assumes
    _open(browser, index)
    sizes = browser.execute_async_script(
        "const done = arguments[arguments.length - 1], srcs = arguments[0];"
        "Promise.all(srcs.map((s) => new Promise((ok) => { const i = new Image();"
        "i.onload = () => ok([i.naturalWidth, i.naturalHeight]); i.onerror = () => ok(null); i.src = s; })))"
        ".then(done);",
        [sp["src"] for sp in sprites],
    )
    assert sizes == [[sp["cols"] * sp["w"], sp["rows"] * sp["h"]] for sp in sprites]
    on_disk = {p.name for p in (index.parent / "img").iterdir()}
    assert on_disk == {Path(sp["src"]).name for sp in sprites}  # nothing written that the page does not use


def test_the_buffer_view_browses_its_episodes_and_segments(browser, page, store, tmp_path):
    from ravla.store import open_store

    buffer = open_store(store, create=False).read_buffer("context")
    episodes = sorted({int(e) for e in buffer.episode})
    _open(browser, page["index"])
    browser.find_element("id", "to-buffer").click()
    rows = browser.find_elements("css selector", "table#episodes tr")[1:]
    assert [int(r.find_element("tag name", "a").text) for r in rows] == episodes
    rows[0].find_element("tag name", "a").click()
    segs = browser.find_elements("css selector", ".seg")
    assert sorted(int(s.get_attribute("data-row")) for s in segs) == [
        i for i in range(len(buffer)) if int(buffer.episode[i]) == episodes[0]
    ]
    assert _errors(browser) == []
    _shot(browser, "buffer", tmp_path)


def test_a_store_without_rollouts_says_so_on_the_page(browser, store, tmp_path):
    ev = _results(store)
    for m in ev["methods"].values():
        m["rollouts"] = []  # as an evaluation made with keep_rollouts 0, or before the viewer
    bare = write_view(store, tmp_path / "bare", evaluation=ev)
    assert bare["rollouts"] == 0
    _open(browser, bare["index"])
    assert "kept no rollouts" in browser.find_element("css selector", ".note").text
    assert len(browser.find_elements("css selector", "table#results .cell")) == len(ev["methods"])
    assert _errors(browser) == []

    unevaluated = tmp_path / "stores" / store.name  # the store as it was before evaluate and report ran
    shutil.copytree(store, unevaluated, ignore=shutil.ignore_patterns("evaluate", "report"))
    nothing = write_view(unevaluated, tmp_path / "nothing")
    assert nothing["rollouts"] == 0
    _open(browser, nothing["index"])
    assert "no evaluation" in browser.find_element("css selector", ".note").text
    assert _errors(browser) == []


def test_the_command_writes_the_page_and_names_a_wrong_buffer_in_one_line(store, tmp_path):
    cmd = [sys.executable, "-m", "ravla.cli", "report", "view", str(store), "--out", str(tmp_path / "v")]
    ok = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert "8 rollouts" in ok.stdout and (tmp_path / "v" / "index.html").is_file()
    images = sorted(p.name for p in (tmp_path / "v" / "img").iterdir())
    bad = subprocess.run([*cmd, "--buffer", "nope"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2
    assert sorted(p.name for p in (tmp_path / "v" / "img").iterdir()) == images  # the page made before is intact
    assert bad.stderr.strip() == "error: --buffer: no buffer 'nope' in the store; buffers: context, train"


def test_serve_hands_the_page_to_a_browser_on_localhost(store, tmp_path):
    import urllib.request

    cmd = [sys.executable, "-m", "ravla.cli", "report", "view", str(store), "--out", str(tmp_path / "s")]
    proc = subprocess.Popen([*cmd, "--serve", "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = None
        for line in proc.stdout:
            if line.startswith("serving "):
                url = line.split()[1]
                break
        assert url and url.startswith("http://127.0.0.1:"), proc.stderr.read() if proc.poll() is not None else url
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b"id=data" in r.read()
    finally:
        proc.terminate()
        proc.wait(timeout=30)
