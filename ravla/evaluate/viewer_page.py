"""The rollout viewer's page: HTML, CSS and a plain script (no library), the data inline as JSON.

:func:`render_page` takes what :mod:`ravla.evaluate.viewer` gathered and returns ``index.html``.
The script routes on the URL's fragment, so the page works from ``file://``:

- ``#/``: the results table (success, Wilson 95 % interval; a cell links to a rollout) and the
  kept rollouts with filters by task, method and outcome;
- ``#/rollout/<task>/<seed>/<method>``: every method's rollout of that task and seed side by side
  on one step scrubber (``<method>`` is the one in focus);
- ``#/buffer`` and ``#/buffer/<episode>``: the buffer's episodes and their segments.

Elements the browser tests read: ``table#results a.cell`` (``data-method``, ``data-task``,
``data-successes``, ``data-trials``), ``input#scrub``, ``div.col[data-method]`` with its
``.seg-ids[data-ids]`` (the segment rows of the chunk at the scrubber's step) and ``.no-context``.
"""

from __future__ import annotations

import json
import math
from typing import Any


def render_page(page: dict[str, Any]) -> str:
    data = json.dumps(_finite(page), separators=(",", ":")).replace("</", "<\\/")  # never ends the script tag
    title = _escape(f"ravla rollouts: {page.get('title')}")
    return (
        "<!doctype html>\n<html lang=en><head><meta charset=utf-8>"
        '<meta name=viewport content="width=device-width, initial-scale=1">'
        f'<title>{title}</title><link rel=icon href="data:,"><style>{CSS}</style></head>\n'
        '<body><header><a href="#/" class=home>ravla rollout viewer</a> <span id=title></span>'
        '<nav><a href="#/">results</a> <a href="#/buffer" id=nav-buffer>buffer</a></nav></header>\n'
        "<main id=app></main>\n"
        f'<script type="application/json" id=data>{data}</script>\n'
        f"<script>{SCRIPT}</script>\n</body></html>\n"
    )


def _finite(x: Any) -> Any:
    """NaN and infinities as null: JSON has neither."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    return x


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:0;color:#222;background:#fafafa}
header{background:#263238;color:#eee;padding:6px 14px;display:flex;gap:16px;align-items:center}
header a{color:#cfd8dc;text-decoration:none}header nav{margin-left:auto;display:flex;gap:12px}
header .home{font-weight:600;color:#fff}
main{padding:10px 16px}
h1{font-size:20px;margin:6px 0}h2{font-size:17px;margin:8px 0 4px}h3{font-size:15px;margin:2px 0}
.note{background:#fff8e1;border:1px solid #ffe082;padding:6px 10px;margin:6px 0;border-radius:4px}
table{border-collapse:collapse;margin:6px 0;background:#fff}
th,td{border:1px solid #ddd;padding:3px 8px;text-align:right;white-space:nowrap}
th:first-child,td:first-child{text-align:left}
td.ref{color:#666;font-style:italic}
a.cell{text-decoration:none;color:#1565c0}a.cell:hover{text-decoration:underline}
.ci{color:#777;font-size:12px}
.filters{display:flex;gap:12px;margin:8px 0}
.ok{color:#2e7d32;font-weight:600}.bad{color:#c62828;font-weight:600}
.controls{display:flex;gap:10px;align-items:center;margin:6px 0;position:sticky;top:0;background:#fafafa;
 padding:4px 0;z-index:2}
#scrub{width:420px}
.cols{display:flex;gap:12px;align-items:flex-start;overflow-x:auto;padding-bottom:10px}
.col{background:#fff;border:1px solid #ddd;border-radius:6px;padding:8px;min-width:300px;max-width:430px;
 flex:0 0 auto}
.col.focus{border:2px solid #1565c0}
.frame{image-rendering:pixelated;background-repeat:no-repeat;border:1px solid #333;position:relative}
.frame .ended{position:absolute;left:0;right:0;bottom:0;background:rgba(0,0,0,.6);color:#fff;font-size:12px;
 padding:2px 4px}
.cams{color:#777;font-size:12px}
.chunk{margin-top:6px;font-size:13px}
.seg{margin:4px 0;padding:3px;border-left:4px solid #9e9e9e;background:#f5f5f5}
.seg.same{border-left-color:#2e7d32}.seg.other{border-left-color:#c62828}
.seg .label{font-size:12px;color:#333}
.strip{display:flex;gap:2px;margin-top:2px}
.strip .frame{border:0}
.no-context{color:#555;font-style:italic}
.plots{display:flex;flex-wrap:wrap;gap:4px;margin-top:4px}
.plots svg{background:#fcfcfc;border:1px solid #eee}
svg text{font:10px system-ui,sans-serif;fill:#555}
.legend{font-size:11px;color:#666}
.eplist td{text-align:left}
"""

SCRIPT = r"""
"use strict";
const D = JSON.parse(document.getElementById("data").textContent);
const app = document.getElementById("app");
const SVGNS = "http://www.w3.org/2000/svg";
let timer = null;

function el(tag, attrs, ...kids) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v == null) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const k of kids) if (k != null) e.append(k);
  return e;
}
function svg(tag, attrs, ...kids) {
  const e = document.createElementNS(SVGNS, tag);
  for (const [k, v] of Object.entries(attrs || {})) if (v != null) e.setAttribute(k, v);
  for (const k of kids) if (k != null) e.append(k);
  return e;
}
const fmt = (x, d = 3) => (x == null || Number.isNaN(x) ? "\u2013" : Number(x).toFixed(d));
const enc = encodeURIComponent;
const clamp = (x, lo, hi) => Math.max(lo, Math.min(hi, x));
const methodNames = () => Object.keys((D.evaluation || {}).methods || {});
const methodInfo = (m) => ((D.evaluation || {}).methods || {})[m] || {};
const rolloutLink = (r) => `#/rollout/${enc(r.task)}/${r.seed}/${enc(r.method)}`;

function setFrame(div, sp, i, scale) {
  i = clamp(i, 0, sp.n - 1);
  const r = Math.floor(i / sp.cols), c = i % sp.cols;
  div.style.width = `${sp.w * scale}px`;
  div.style.height = `${sp.h * scale}px`;
  div.style.backgroundImage = `url("${sp.src}")`;
  div.style.backgroundSize = `${sp.cols * sp.w * scale}px ${sp.rows * sp.h * scale}px`;
  div.style.backgroundPosition = `-${c * sp.w * scale}px -${r * sp.h * scale}px`;
  div.dataset.frame = String(i);
}
function frameDiv(sp, i, scale) {
  const d = el("div", { class: "frame" });
  setFrame(d, sp, i, scale);
  return d;
}
const fitScale = (sp, w, h) => Math.min(h / sp.h, w / sp.w);

function notes() {
  return (D.notes || []).map((n) => el("div", { class: "note", text: n }));
}

// -- index ----------------------------------------------------------------------------------------
function showIndex() {
  app.append(el("h1", { text: `Rollouts of ${D.title}` }),
    el("p", { class: "legend", text: `store ${D.store} \u00b7 page made ${D.generated}` }), ...notes());
  if (D.buffer) {
    const B = D.buffer;
    app.append(el("p", {}, el("a", { href: "#/buffer", id: "to-buffer",
      text: `Browse the buffer ${B.name}: ${B.episodes.length} episodes, ${B.segments || 0} segments` })));
  }
  const E = D.evaluation;
  if (!E) return;
  app.append(el("h2", { text: "Success per method and task" }),
    el("p", { class: "legend", text: `${E.trials_per_task} trials per task and method; successes/trials, ` +
      "rate, Wilson 95 % interval. A cell opens that method's first kept rollout of the task, beside " +
      "the other methods on the same seed." }));
  const table = el("table", { id: "results" });
  const head = el("tr", {}, el("th", { text: "Method" }));
  for (const t of E.tasks) {
    head.append(el("th", { text: E.in_distribution.includes(t) ? `${t} (in distribution)` : t }));
  }
  head.append(el("th", { text: "Average" }));
  table.append(head);
  for (const m of methodNames()) {
    const info = methodInfo(m);
    const name = m + (info.reference ? " (reference)" : "");
    const row = el("tr", {}, el("td", { class: info.reference ? "ref" : null, text: name }));
    for (const t of E.tasks) {
      const c = info.tasks[t];
      const td = el("td");
      if (c) {
        const first = D.rollouts.filter((r) => r.method === m && r.task === t).sort((a, b) => a.seed - b.seed)[0];
        const text = [el("span", { text: `${c.successes}/${c.trials} ` }), el("span", { text: fmt(c.rate, 2) }),
          el("span", { class: "ci", text: ` [${fmt(c.ci95[0], 2)}, ${fmt(c.ci95[1], 2)}]` })];
        const attrs = { class: "cell", "data-method": m, "data-task": t, "data-successes": c.successes,
          "data-trials": c.trials };
        td.append(first ? el("a", { ...attrs, href: rolloutLink(first) }, ...text)
          : el("span", { ...attrs, title: "no rollout of it kept" }, ...text));
      } else td.textContent = "\u2013";
      row.append(td);
    }
    const a = info.average;
    row.append(el("td", { text: a ? `${a.successes}/${a.trials} ${fmt(a.rate, 2)}` : "\u2013" }));
    table.append(row);
  }
  app.append(table);
  for (const [t, why] of Object.entries(E.not_evaluated || {})) {
    app.append(el("div", { class: "note", text: `Not evaluated: ${t} (${why})` }));
  }
  if (!D.rollouts.length) return;
  app.append(el("h2", { text: `Kept rollouts (${D.rollouts.length})` }));
  const pick = (id, label, values) => {
    const s = el("select", { id }, el("option", { value: "", text: `every ${label}` }));
    for (const v of values) s.append(el("option", { value: v, text: v }));
    return el("label", {}, `${label} `, s);
  };
  const uniq = (xs) => [...new Set(xs)];
  app.append(el("div", { class: "filters" }, pick("f-task", "task", uniq(D.rollouts.map((r) => r.task))),
    pick("f-method", "method", uniq(D.rollouts.map((r) => r.method))),
    pick("f-outcome", "outcome", ["success", "failure"])));
  const list = el("table", { id: "rollouts" }, el("tr", {}, ...["task", "seed", "method", "outcome", "steps",
    "same-task share", "mean deviation", "kB"].map((h) => el("th", { text: h }))));
  for (const r of D.rollouts) {
    const st = rolloutStats(r);
    const outcome = r.success ? "success" : "failure";
    list.append(el("tr", { "data-task": r.task, "data-method": r.method, "data-outcome": outcome },
      el("td", {}, el("a", { href: rolloutLink(r), text: r.task })), el("td", { text: r.seed }),
      el("td", { text: r.method }), el("td", { class: r.success ? "ok" : "bad", text: outcome }),
      el("td", { text: r.steps }), el("td", { text: fmt(st.same, 2) }), el("td", { text: fmt(st.dev, 3) }),
      el("td", { text: (r.bytes / 1e3).toFixed(0) })));
  }
  app.append(list);
  const apply = () => {
    const want = { task: document.getElementById("f-task").value, method: document.getElementById("f-method").value,
      outcome: document.getElementById("f-outcome").value };
    for (const tr of list.querySelectorAll("tr[data-task]")) {
      const show = Object.entries(want).every(([k, v]) => !v || tr.dataset[k] === v);
      tr.style.display = show ? "" : "none";
    }
  };
  for (const id of ["f-task", "f-method", "f-outcome"]) document.getElementById(id).addEventListener("change", apply);
}

function sameShare(c, task) {
  const ts = c.segments.map((s) => s.task).filter((t) => t != null);
  return ts.length ? ts.filter((t) => t === task).length / ts.length : null;
}
function rolloutStats(r) {
  let same = 0, n = 0, dev = 0, nd = 0;
  for (const c of r.chunks) {
    const s = sameShare(c, r.task);
    if (s != null) { same += s; n++; }
    for (const d of c.deviation || []) if (d != null) { dev += d; nd++; }
  }
  return { same: n ? same / n : null, dev: nd ? dev / nd : null };
}

// -- one task and seed, every method -------------------------------------------------------------
function showRollout(task, seed, focus) {
  const rs = D.rollouts.filter((r) => r.task === task && r.seed === seed);
  const E = D.evaluation || { instructions: {}, subgoals: {} };
  const sub = E.subgoals[task] ? ` \u00b7 sub-goal: ${E.subgoals[task]}` : "";
  app.append(el("h1", { text: `${task} \u00b7 seed ${seed}` }),
    el("p", { text: `\u201c${E.instructions[task] || ""}\u201d` + sub }));
  const seeds = [...new Set(D.rollouts.filter((r) => r.task === task).map((r) => r.seed))].sort((a, b) => a - b);
  const nav = el("p", {}, "seeds: ");
  for (const s of seeds) {
    const href = `#/rollout/${enc(task)}/${s}/${enc(focus || "")}`;
    nav.append(s === seed ? el("b", { text: `${s} ` }) : el("a", { href, text: `${s} ` }));
  }
  app.append(nav);
  if (!rs.length) {
    app.append(el("div", { class: "note", text: "No kept rollout of this task and seed." }));
    return;
  }
  const missing = methodNames().filter((m) => !rs.some((r) => r.method === m));
  if (missing.length) {
    app.append(el("div", { class: "note", text: `No rollout kept on this seed for: ${missing.join(", ")}` }));
  }
  const last = Math.max(...rs.map((r) => r.steps));
  const scrub = el("input", { id: "scrub", type: "range", min: 0, max: last, value: 0, step: 1 });
  const label = el("span", { id: "step-label" });
  const play = el("button", { id: "play", text: "play" });
  const focused = rs.find((r) => r.method === focus) || rs[0];
  const jump = (dir) => {
    const s = +scrub.value, starts = focused.chunks.map((c) => c.step);
    const next = dir > 0 ? starts.find((x) => x > s) : [...starts].reverse().find((x) => x < s);
    if (next != null) setStep(next);
  };
  app.append(el("div", { class: "controls" }, play,
    el("button", { id: "prev-chunk", text: "\u25c0 chunk", onclick: () => jump(-1) }), scrub,
    el("button", { id: "next-chunk", text: "chunk \u25b6", onclick: () => jump(1) }), label,
    el("span", { class: "legend", text: `chunks of ${focused.method}; \u2190/\u2192 one step` })));
  const cols = el("div", { class: "cols" });
  const views = rs.map((r) => column(r, r === focused));
  for (const v of views) cols.append(v.el);
  app.append(cols);
  function setStep(s) {
    s = clamp(Math.round(s), 0, last);
    scrub.value = String(s);
    label.textContent = `step ${s} / ${last}`;
    for (const v of views) v.update(s);
  }
  scrub.addEventListener("input", () => setStep(+scrub.value));
  for (const v of views) v.onseek = setStep;
  play.addEventListener("click", () => {
    if (timer) { clearInterval(timer); timer = null; play.textContent = "play"; return; }
    if (+scrub.value >= last) setStep(0);
    play.textContent = "pause";
    timer = setInterval(() => {
      if (+scrub.value >= last) { clearInterval(timer); timer = null; play.textContent = "play"; return; }
      setStep(+scrub.value + 1);
    }, 80);
  });
  document.onkeydown = (e) => {
    if (e.target.tagName === "SELECT") return;
    if (e.key === "ArrowRight") setStep(+scrub.value + 1);
    if (e.key === "ArrowLeft") setStep(+scrub.value - 1);
  };
  setStep(0);
  views.find((v) => v.focus)?.el.scrollIntoView({ block: "nearest", inline: "center" });
}

function column(r, focus) {
  const info = methodInfo(r.method);
  const div = el("div", { class: "col" + (focus ? " focus" : ""), "data-method": r.method, "data-rollout": r.id });
  const scheme = info.kind === "method" ? info.grounding : info.kind;
  const kind = info.reference ? ` \u00b7 ${scheme} (reference)` : (info.grounding ? ` \u00b7 ${info.grounding}` : "");
  div.append(el("h3", {}, r.method, el("span", { class: "legend", text: kind })),
    el("div", {}, el("span", { class: r.success ? "ok" : "bad", text: r.success ? "success" : "failure" }),
      ` in ${r.steps} of ${r.budget} steps` +
        (r.subgoal_step != null ? ` \u00b7 sub-goal at step ${r.subgoal_step}` : " \u00b7 sub-goal not reached")));
  let frame = null, ended = null;
  if (r.sprite) {
    const scale = fitScale(r.sprite, 400, 240);
    frame = frameDiv(r.sprite, 0, scale);
    frame.dataset.scale = String(scale);
    ended = el("div", { class: "ended" });
    frame.append(ended);
    div.append(frame, el("div", { class: "cams", text: (D.cameras || []).join(" | ") }));
  } else div.append(el("div", { class: "note", text: "No frames kept for this rollout (evaluate.videos off?)." }));
  const tl = timeline(r);
  div.append(tl.el);
  const retrieves = r.chunks.some((c) => c.segments.length);
  const chunkBox = el("div", { class: "chunk" });
  div.append(chunkBox);
  if (!retrieves) {
    const why = info.kind === "expert" ? "the scripted expert: privileged state, no model"
      : info.kind === "method" && info.context ? "no segments recorded"
      : info.kind === "method" ? `grounding ${info.grounding}: no context buffer`
      : `${info.kind || "a scripted policy"}: no model`;
    chunkBox.append(el("p", { class: "no-context",
      text: `${r.method} retrieves no context (${why}); nothing retrieved to show beside the scene.` }));
  }
  const plots = el("div", { class: "plots" });
  div.append(plots);
  let shown = -2;
  const view = { el: div, focus, onseek: null, update: null };
  tl.onseek = (s) => view.onseek && view.onseek(s);
  view.update = (step) => {
    if (frame) {
      let i = 0;
      while (i + 1 < r.frame_steps.length && r.frame_steps[i + 1] <= step) i++;
      setFrame(frame, r.sprite, i, +frame.dataset.scale);
      ended.textContent = step > r.steps ? `ended at step ${r.steps}: ${r.success ? "success" : "failure"}`
        : `step ${step}`;
    }
    tl.cursor(Math.min(step, r.steps));
    let c = -1;
    while (c + 1 < r.chunks.length && r.chunks[c + 1].step <= step) c++;
    if (c === shown) return;
    shown = c;
    if (retrieves) showChunk(chunkBox, r, c);
    plots.replaceChildren(...(c >= 0 ? actionPlots(r.chunks[c]) : []));
  };
  return view;
}

function showChunk(box, r, c) {
  box.replaceChildren();
  const ch = r.chunks[c];
  box.append(el("div", {}, el("b", { text: `chunk ${c + 1}/${r.chunks.length}` }),
    ` planned at step ${ch.step}, ${ch.executed} action(s) executed`));
  const dev = (ch.deviation || []).filter((d) => d != null);
  const mean = dev.length ? fmt(dev.reduce((a, b) => a + b, 0) / dev.length) : "\u2013";
  box.append(el("div", { class: "legend", text: `distance ${fmt(ch.distance)} \u00b7 w ${fmt(ch.weight)} \u00b7 ` +
    `deviation of the executed steps from A\u2032\u2081 ${mean}` }));
  const ids = ch.segments.map((s) => s.row);
  box.append(el("div", { class: "seg-ids", "data-ids": ids.join(","),
    text: `retrieved rows: ${ids.join(", ") || "none"}` }));
  ch.segments.forEach((s, k) => {
    const seg = s.key != null ? D.segments[s.key] : null;
    const same = s.task === r.task;
    const row = el("div", { class: "seg " + (same ? "same" : "other"), "data-row": s.row },
      el("div", { class: "label", text: `${k + 1}. row ${s.row} \u00b7 ${s.task} \u00b7 episode ${s.episode} ` +
        `\u00b7 t ${s.t} \u00b7 score ${fmt(s.score)}` }));
    if (seg) row.append(strip(seg, 4));
    else row.append(el("div", { class: "legend", text: "(this row is not in the store's buffer now)" }));
    box.append(row);
  });
}

function strip(seg, n) {
  const ep = D.episodes[String(seg.episode)];
  const box = el("div", { class: "strip" });
  if (!ep || !ep.sprite) return box;
  const scale = fitScale(ep.sprite, 120, 44);
  const len = Math.max(1, seg.length);
  for (let j = 0; j < n; j++) {
    const t = seg.t + Math.round((j * (len - 1)) / Math.max(1, n - 1));
    const d = frameDiv(ep.sprite, Math.round(t / ep.stride), scale);
    d.title = `episode ${seg.episode}, step ${t}`;
    box.append(d);
  }
  return box;
}

function timeline(r) {
  const W = 380, H = 58, x = (s) => (s / Math.max(1, r.budget)) * W;
  const g = svg("svg", { width: W, height: H + 14, class: "timeline" });
  const devs = [];
  for (const c of r.chunks) (c.deviation || []).forEach((d, j) => { if (d != null) devs.push([c.step + j, d]); });
  const dmax = Math.max(1e-9, ...devs.map((p) => p[1]));
  r.chunks.forEach((c, i) => {
    const end = i + 1 < r.chunks.length ? r.chunks[i + 1].step : r.steps;
    const s = sameShare(c, r.task);
    const colour = s == null ? "#bdbdbd" : `rgb(${Math.round(200 * (1 - s))},${Math.round(60 + 120 * s)},60)`;
    g.append(svg("rect", { x: x(c.step), y: 0, width: Math.max(1, x(end) - x(c.step)), height: 12, fill: colour },
      svg("title", {}, `chunk ${i + 1} at step ${c.step}: same-task share ${fmt(s, 2)}`)));
  });
  if (devs.length) g.append(svg("polyline", { fill: "none", stroke: "#6a1b9a", "stroke-width": 1.2,
    points: devs.map(([s, d]) => `${x(s)},${H - 4 - (d / dmax) * (H - 22)}`).join(" ") }));
  if (r.subgoal_step != null) {
    const at = x(r.subgoal_step);
    g.append(svg("line", { x1: at, x2: at, y1: 0, y2: H, stroke: "#1565c0", "stroke-dasharray": "3,2" },
      svg("title", {}, `sub-goal reached at step ${r.subgoal_step}`)));
  }
  g.append(svg("line", { x1: x(r.steps), x2: x(r.steps), y1: 0, y2: H, stroke: r.success ? "#2e7d32" : "#c62828",
    "stroke-width": 2 }));
  const cur = svg("line", { x1: 0, x2: 0, y1: 0, y2: H, stroke: "#000" });
  const key = `bar: same-task share \u00b7 line: deviation (max ${fmt(dmax, 2)})` +
    (r.subgoal_step != null ? " \u00b7 dashed: sub-goal" : "");
  g.append(cur, svg("text", { x: 0, y: H + 12 }, key));
  const out = { el: g, onseek: null, cursor: (s) => { cur.setAttribute("x1", x(s)); cur.setAttribute("x2", x(s)); } };
  g.addEventListener("click", (e) => out.onseek && out.onseek((e.offsetX / W) * r.budget));
  return out;
}

function actionPlots(ch) {
  const top = ch.segments.length && ch.segments[0].key != null ? D.segments[ch.segments[0].key] : null;
  const A = ch.actions.length ? ch.actions[0].length : 0;
  const out = [];
  const W = 124, H = 62;
  for (let d = 0; d < A; d++) {
    const mine = ch.actions.map((a) => a[d]);
    const theirs = top ? top.chunk.map((a) => a[d]) : [];
    const all = [...mine, ...theirs];
    let lo = Math.min(...all), hi = Math.max(...all);
    if (hi - lo < 1e-6) { lo -= 0.5; hi += 0.5; }
    const h = Math.max(mine.length, theirs.length, 2);
    const px = (i) => 4 + (i / (h - 1)) * (W - 8), py = (v) => H - 12 - ((v - lo) / (hi - lo)) * (H - 22);
    const line = (vs, attrs) =>
      svg("polyline", { fill: "none", points: vs.map((v, i) => `${px(i)},${py(v)}`).join(" "), ...attrs });
    const name = (D.action_names || [])[d] || `a${d}`;
    const g = svg("svg", { width: W, height: H, class: "plot", "data-dim": d });
    if (theirs.length) g.append(line(theirs, { stroke: "#ef6c00", "stroke-dasharray": "4,2", "stroke-width": 1.4 }));
    g.append(line(mine, { stroke: "#90a4ae", "stroke-width": 1 }));
    g.append(line(mine.slice(0, ch.executed), { stroke: "#1565c0", "stroke-width": 2 }));
    // a policy that answers one action per call (the expert, random): a dot, not a line
    if (mine.length === 1) g.append(svg("circle", { cx: W / 2, cy: py(mine[0]), r: 3, fill: "#1565c0" }));
    g.append(svg("text", { x: 4, y: H - 2 }, `${name} [${lo.toPrecision(2)}, ${hi.toPrecision(2)}]`));
    out.push(g);
  }
  if (A) {
    out.push(el("div", { class: "legend",
      text: "blue: executed \u00b7 grey: rest of the chunk \u00b7 orange dashed: top-1 retrieved chunk " +
        "A\u2032\u2081" }));
  }
  return out;
}

// -- the buffer ----------------------------------------------------------------------------------
function showBuffer(ep) {
  const B = D.buffer;
  if (!B) {
    app.append(el("div", { class: "note",
      text: "This page was made without a buffer: `ravla report view STORE --buffer context` adds it." }));
    return;
  }
  app.append(el("h1", { text: `Buffer ${B.name}: ${B.episodes.length} episodes, ${B.segments || 0} segments` }));
  if (B.note) app.append(el("div", { class: "note", text: B.note }));
  const used = {};
  for (const r of D.rollouts) {
    for (const c of r.chunks) for (const s of c.segments) used[s.key] = (used[s.key] || 0) + 1;
  }
  if (ep == null) {
    const heads = ["episode", "task", "split", "seed", "steps", "segments", "retrieved in the kept rollouts"];
    const t = el("table", { class: "eplist", id: "episodes" },
      el("tr", {}, ...heads.map((h) => el("th", { text: h }))));
    for (const e of B.episodes) {
      const m = D.episodes[String(e.episode)] || {};
      t.append(el("tr", {}, el("td", {}, el("a", { href: `#/buffer/${e.episode}`, text: e.episode })),
        el("td", { text: m.task }), el("td", { text: m.split }), el("td", { text: m.seed }),
        el("td", { text: m.length }), el("td", { text: e.segments.length }),
        el("td", { text: e.segments.reduce((a, k) => a + (used[k] || 0), 0) })));
    }
    app.append(t);
    return;
  }
  const e = B.episodes.find((x) => String(x.episode) === String(ep));
  const m = D.episodes[String(ep)];
  if (!e || !m) { app.append(el("div", { class: "note", text: `No episode ${ep} in this buffer.` })); return; }
  app.append(el("h2", { text: `episode ${ep} \u00b7 ${m.task} \u00b7 seed ${m.seed}` }),
    el("p", { text: `\u201c${m.instruction}\u201d` }));
  const last = Math.max(0, m.length - 1);
  const scrub = el("input", { id: "scrub", type: "range", min: 0, max: last, value: 0 });
  const label = el("span");
  app.append(el("div", { class: "controls" }, scrub, label));
  let frame = null;
  if (m.sprite) {
    const sc = fitScale(m.sprite, 400, 240);
    frame = frameDiv(m.sprite, 0, sc);
    frame.dataset.scale = String(sc);
    app.append(frame);
  }
  const list = el("div");
  app.append(list);
  const rows = e.segments.map((k) => {
    const s = D.segments[k];
    const div = el("div", { class: "seg", "data-row": s.row },
      el("div", { class: "label", text: `row ${s.row} \u00b7 t ${s.t} \u00b7 ${s.length} steps \u00b7 ` +
        `retrieved ${used[k] || 0} time(s) in the kept rollouts` }), strip(s, 4));
    list.append(div);
    return [s, div];
  });
  const set = (t) => {
    scrub.value = String(t);
    label.textContent = `step ${t} / ${last}`;
    if (frame) setFrame(frame, m.sprite, Math.round(t / m.stride), +frame.dataset.scale);
    for (const [s, div] of rows) div.classList.toggle("same", s.t <= t && t < s.t + s.length);
  };
  scrub.addEventListener("input", () => set(+scrub.value));
  set(0);
}

function route() {
  if (timer) { clearInterval(timer); timer = null; }
  document.onkeydown = null;
  app.replaceChildren();
  document.getElementById("title").textContent = D.title;
  document.getElementById("nav-buffer").style.display = D.buffer ? "" : "none";
  const parts = location.hash.replace(/^#\/?/, "").split("/").filter((p) => p !== "").map(decodeURIComponent);
  if (parts[0] === "rollout") showRollout(parts[1], Number(parts[2]), parts[3]);
  else if (parts[0] === "buffer") showBuffer(parts[1]);
  else showIndex();
  window.scrollTo(0, 0);
}
window.addEventListener("hashchange", route);
route();
"""
