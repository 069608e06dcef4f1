// Helpers shared by the pages: API calls with the one error shape, formatting, messages.
"use strict";

async function api(method, url, body) {
  const opts = { method, headers: {} };
  if (body !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const res = await fetch(url, opts);
  let data = null;
  try { data = await res.json(); } catch (e) { data = null; }
  if (!res.ok) {
    const msg = data && data.error ? data.error : `${method} ${url} failed (${res.status})`;
    const err = new Error(msg);
    err.status = res.status;
    throw err;
  }
  return data;
}

function fmt(x, digits = 3) {
  return x === null || x === undefined || Number.isNaN(x) ? "–" : Number(x).toFixed(digits);
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return node;
}

function showError(msg) {
  const box = document.getElementById("error");
  box.textContent = msg;
  box.style.display = msg ? "block" : "none";
}

function showNotice(msg) {
  const box = document.getElementById("notice");
  if (!box) return;
  box.textContent = msg;
  box.style.display = msg ? "block" : "none";
  if (msg) setTimeout(() => { if (box.textContent === msg) box.style.display = "none"; }, 4000);
}

function projectFromPath() {
  const m = location.pathname.match(/^\/projects\/([^/]+)/);
  return m ? decodeURIComponent(m[1]) : null;
}

// A row of a job with a progress bar and a cancel button; returns the element.
function jobRow(job, onCancel) {
  const label = { label: "auto-label", optimise: "re-optimise", export: "export" }[job.task] || job.task;
  const pct = Math.round(100 * (job.progress || 0));
  const detail = job.live && job.live.iteration !== undefined && job.live.iterations
    ? `iteration ${job.live.iteration + 1}/${job.live.iterations}`
    : `${job.done + job.failed}/${job.total || "?"}`;
  const row = el("div", { class: "job", "data-job": job.id, "data-state": job.state },
    el("span", {}, `${label} #${job.id}`),
    el("progress", { max: "100", value: String(pct) }),
    el("span", { class: "muted" }, `${pct}% · ${detail} · ${job.state}${job.message ? " · " + job.message : ""}`));
  if (job.state === "running" && onCancel) row.append(el("button", { onclick: () => onCancel(job) }, "Cancel"));
  return row;
}
