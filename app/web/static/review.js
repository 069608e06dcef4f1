// The review page: the 3D view (viser, in the frame) beside the pair's facts and the decisions.
"use strict";

const project = projectFromPath();
const pairId = Number(location.pathname.split("/").pop());
const base = `/api/projects/${encodeURIComponent(project)}`;
const historyKey = `sfl-history-${project}`;
let pair = null;
let jobTimer = null;
let view = null; // this page's own 3D view: {view (token), path}
const viewKey = `sfl-view-${project}-${pairId}`; // per tab: a reload keeps its view

function dl(id, rows) {
  document.getElementById(id).replaceChildren(...rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)]));
}

function pairUrl(id) { return `/projects/${encodeURIComponent(project)}/pairs/${id}`; }

function visited() { return JSON.parse(sessionStorage.getItem(historyKey) || "[]"); }

function goTo(id) {
  const h = visited();
  if (h[h.length - 1] !== pairId) h.push(pairId);
  sessionStorage.setItem(historyKey, JSON.stringify(h.slice(-200)));
  location.href = pairUrl(id);
}

async function goNext() {
  try {
    const { pair: nxt } = await api("GET", `${base}/pairs/next?after=${pairId}`);
    if (nxt) goTo(nxt.id); else showNotice("No other labelled pair is waiting for review.");
  } catch (e) { showError(e.message); }
}

async function goPrevious() {
  const h = visited();
  while (h.length && h[h.length - 1] === pairId) h.pop();
  if (h.length) {
    const id = h.pop();
    sessionStorage.setItem(historyKey, JSON.stringify(h));
    location.href = pairUrl(id);
    return;
  }
  try {
    const { reviews } = await api("GET", `${base}/reviews?limit=5`);
    const other = reviews.find((r) => r.pair_id !== pairId);
    if (other) location.href = pairUrl(other.pair_id); else showNotice("No previous pair.");
  } catch (e) { showError(e.message); }
}

async function decide(decision) {
  const reviewer = document.getElementById("reviewer").value.trim();
  if (!reviewer) { showError("Enter your name as reviewer first."); document.getElementById("reviewer").focus(); return; }
  localStorage.setItem("sfl-reviewer", reviewer);
  const edits = Number(document.body.dataset.edits || 0);
  if (edits) { showError(`Save or discard your ${edits} unsaved edit${edits === 1 ? "" : "s"} first: a decision judges a saved fit.`); return; }
  try {
    const res = await api("POST", `${base}/pairs/${pairId}/reviews`,
      { decision, reviewer, note: document.getElementById("note").value, fit_id: pair.fit_id ?? null });
    showError("");
    showNotice(`${decision === "accept" ? "Accepted" : "Rejected"} pair ${pairId}.`);
    document.body.dataset.decision = decision;
    render(res.pair);
    if (document.getElementById("advance").checked && res.next) setTimeout(() => goTo(res.next.id), 400);
  } catch (e) { showError(e.message); }
}

function showBoxes(boxes, selected) {
  // The kept boxes of the fit on screen (the draft's while it is edited), the worst first.
  const body = document.getElementById("boxes");
  document.getElementById("box-count").textContent = `(${boxes.length} kept, worst first)`;
  body.replaceChildren(...boxes.map((b) => el("tr", { class: `box-row${b.box === selected ? " selected" : ""}`, "data-box": b.box, onclick: () => focusBox(b.box), title: `centre ${b.centre.map((v) => v.toFixed(1)).join(", ")} m, size ${b.size.map((v) => v.toFixed(1)).join(" x ")} m` },
    el("td", { class: "num" }, b.box), el("td", { class: "num" }, fmt(b.p_m, 2)),
    el("td", { class: "num" }, fmt(b.speed_m_per_frame, 2)), el("td", { class: "num" }, fmt(b.speed_m_s, 1)),
    el("td", { class: "num" }, fmt(b.yaw_rate_deg_per_frame, 1)), el("td", { class: "num" }, b.n_points),
    el("td", { class: "num" }, fmt(b.quality)), el("td", { class: "num" }, fmt(b.epe)))));
  if (!boxes.length) body.append(el("tr", {}, el("td", { colspan: "8", class: "muted" }, "The fit keeps no box: nothing moves.")));
}

async function loadBoxes(p) {
  const body = document.getElementById("boxes");
  if (!p.fit_id || !p.fit || p.fit.state !== "ok") {
    body.replaceChildren(el("tr", {}, el("td", { colspan: "8", class: "muted" }, "No fit yet.")));
    document.getElementById("box-count").textContent = "";
    return;
  }
  if (view) { await pollDraft(true); return; } // the view's fit, edits included
  try {
    const res = await api("GET", `${base}/pairs/${pairId}/boxes`);
    showBoxes(res.boxes, null);
  } catch (e) { showError(e.message); }
}

let draftVersion = null;

async function pollDraft(force = false) {
  // The fit on screen while it is edited: its box list, live quality and EPE, the edit buttons.
  if (!view) return;
  let d;
  try { d = await api("GET", `/api/viewer/views/${view.view}/draft`); } catch (e) { return; }
  if (!force && d.version === draftVersion) return;
  draftVersion = d.version;
  showDraft(d);
}

function showDraft(d) {
  showBoxes(d.boxes, d.selected);
  const n = d.draft ? d.draft.n_ops : 0;
  document.body.dataset.edits = String(n);
  document.getElementById("draft-state").textContent = n
    ? `${n} unsaved edit${n === 1 ? "" : "s"} of fit #${d.draft.base_fit_id}${d.draft.stale ? ": " + d.draft.stale : ""}.`
    : "No unsaved edits. Select a box (in the list, or in 3D) and edit it in the 3D view's \"Edit boxes\" panel.";
  const rows = [["quality", `${fmt(d.quality)} m`], ["outliers", d.outlier_share === null ? "–" : `${fmt(100 * d.outlier_share, 1)} %`]];
  if (d.epe !== null) rows.push(["EPE", `${fmt(d.epe)} m (every non-ground row)`]);
  if (d.box) rows.push(["selected", `box ${d.box.box}: ${d.box.kept ? "moving" : "static"}, ${d.box.n_points} rows, motion ${fmt(d.box.motion.dx, 2)}, ${fmt(d.box.motion.dy, 2)} m`]);
  dl("draft-scores", rows);
  document.getElementById("save-edits").disabled = !n;
  document.getElementById("discard-edits").disabled = !n;
  document.getElementById("undo-edit").disabled = !(d.draft && d.draft.can_undo);
  document.getElementById("redo-edit").disabled = !(d.draft && d.draft.can_redo);
}

async function draftAction(method, path, body) {
  try {
    const d = await api(method, `/api/viewer/views/${view.view}/${path}`, body);
    if (d.fit) { // saved: the pair has a new revision
      showNotice(`Saved edits as fit #${d.fit.id} (revision of #${d.fit.parent_fit_id}).`);
      render(d.pair);
    } else { draftVersion = d.version; showDraft(d); }
  } catch (e) { showError(e.message); }
}

async function saveEdits() {
  const reviewer = document.getElementById("reviewer").value.trim();
  if (!reviewer) { showError("Enter your name as reviewer first: the edits are saved under it."); document.getElementById("reviewer").focus(); return; }
  localStorage.setItem("sfl-reviewer", reviewer);
  await draftAction("POST", "draft/save", { author: reviewer });
}

async function loadRevisions(p) {
  // Every fit of the pair, newest first: * the current one, A the one a reviewer accepted.
  try {
    const { fits } = await api("GET", `${base}/pairs/${pairId}/fits`);
    const accepted = p.review && p.review.decision === "accept" ? p.review.fit_id : null;
    document.getElementById("revisions").replaceChildren(...fits.map((f) => el("tr", { "data-fit": f.id, class: f.id === p.fit_id ? "selected" : "" },
      el("td", { class: "num" }, `${f.id}${f.id === p.fit_id ? " *" : ""}${f.id === accepted ? " A" : ""}`),
      el("td", {}, `${f.origin || "auto"}${f.state === "ok" ? "" : ` (${f.state})`}`), el("td", {}, f.author || ""),
      el("td", { class: "num" }, f.parent_fit_id ?? ""), el("td", { class: "num" }, fmt(f.quality)),
      el("td", { class: "num" }, fmt(f.epe3d)), el("td", {}, (f.finished_at || f.started_at || "").replace("T", " ").slice(0, 19)))));
  } catch (e) { showError(e.message); }
}

async function focusBox(box) {
  // Select the row and point the 3D view's camera at the box.
  for (const row of document.querySelectorAll("#boxes tr.box-row")) row.classList.toggle("selected", row.dataset.box === String(box));
  if (!view) return;
  try {
    await api("POST", `/api/viewer/views/${view.view}/focus`, { box });
    showDraft(await api("POST", `/api/viewer/views/${view.view}/select`, { box }));
  } catch (e) { showError(e.message); }
}

function render(p) {
  pair = p;
  document.title = `sfl · ${p.name}`;
  document.getElementById("title").textContent = `${p.name} (pair ${p.id})`;
  const status = document.getElementById("status");
  status.textContent = p.status;
  status.className = `badge ${p.status}`;
  const f1 = p.frames[0], f2 = p.frames[1];
  dl("meta", [
    ["source", `${f1.name} (${f1.n_points ?? "?"} pts)`], ["target", `${f2.name} (${f2.n_points ?? "?"} pts)`],
    ["file", p.pair_path || f1.path], ["format", p.pair_format || f1.format], ["flow", p.flow_kind],
    ["preset", p.preset], ["updated", (p.updated_at || "").replace("T", " ").slice(0, 19)],
  ]);
  const fit = p.fit;
  dl("fit", fit ? [
    ["fit", `#${fit.id} (${fit.state})`], ["preset", fit.preset], ["final loss", fmt(fit.final_loss, 4)],
    ["boxes", `${fit.n_boxes ?? "–"} (${fit.n_kept ?? "–"} kept)`], ["moving rows", fit.n_dynamic ?? "–"],
    ["ego motion", (fit.ego_mode ?? "–") + (fit.ego_dt_m === null || fit.ego_dt_m === undefined ? ""
      : ` (${fmt(fit.ego_dt_m)} m, ${fmt(fit.ego_drot_deg, 2)} deg from the poses')`)
      + (fit.ego_flag ? ` · check poses: ${fit.ego_flag}` : "")],
    // The slow movers the scan after the pair confirmed, or why it was not used (none, unreadable).
    ["next scan", fit.next_scan ?? "–"],
    ["time", fit.seconds === null ? "–" : `${fmt(fit.seconds, 1)} s`], ["finished", (fit.finished_at || "").replace("T", " ").slice(0, 19)],
  ] : [["fit", "none yet (auto-label the project or re-optimise)"]]);
  const m = (fit && fit.metrics) || {};
  const rows = [["quality", `${fmt(p.quality)} m (mean distance, lower is better)`],
    ["outliers", p.outlier_share === null ? "–" : `${fmt(100 * p.outlier_share, 1)} % over 0.3 m`]];
  if (p.has_gt) {
    rows.push(["EPE3D", `${fmt(p.epe3d)} m`], ["Acc3D strict", fmt(m.acc3d_strict)], ["Acc3D relax", fmt(m.acc3d_relax)],
      ["outliers (GT)", fmt(m.outliers)], ["EPE dynamic", fmt(m.epe_dynamic)], ["EPE static", fmt(m.epe_static)], ["EPE three-way", fmt(m.epe_threeway)]);
    if (m.mdyn !== undefined) {
      // The Argoverse 2 challenge metric: each meta-class's dynamic normalised EPE (1.0 = no motion labelled).
      const classes = [["CAR", "dyn_car"], ["OTHER_VEHICLES", "dyn_other_vehicles"], ["PEDESTRIAN", "dyn_pedestrian"],
        ["WHEELED_VRU", "dyn_wheeled_vru"]].filter(([, k]) => m[k] !== null && m[k] !== undefined);
      rows.push(["mDyn (AV2)", `${fmt(m.mdyn)} (mean dynamic normalised EPE, lower is better)`],
        ...classes.map(([name, k]) => [`  ${name}`, fmt(m[k])]),
        ["three-way FD / FS / BS", `${fmt(m.epe_fg_dynamic)} / ${fmt(m.epe_fg_static)} / ${fmt(m.epe_bg_static)} m`]);
    }
  } else if (p.flow_kind === "ego-only") {
    rows.push(["ego EPE", `${fmt(p.epe3d)} m (against ego-motion-only flow: moving objects are wrong in it; not ground truth)`]);
  } else if (p.flow_kind === "pseudo") {
    rows.push(["pseudo EPE", `${fmt(p.epe3d)} m (agreement with someone's pseudo-labels; not ground truth)`]);
  } else rows.push(["ground truth", "none"]);
  dl("scores", rows);
  const r = p.review;
  document.getElementById("last-review").textContent = r
    ? `last decision: ${r.decision} by ${r.reviewer} at ${r.created_at.replace("T", " ").slice(0, 19)}${r.note ? " · " + r.note : ""}` : "not reviewed yet";
  loadBoxes(p);
  loadRevisions(p);
  document.getElementById("accept").disabled = !p.fit_id || p.status === "labelling";
  document.getElementById("reject").disabled = p.status === "labelling";
}

async function watchJob(jobId) {
  clearInterval(jobTimer);
  const box = document.getElementById("job");
  const tick = async () => {
    try {
      const job = await api("GET", `${base}/jobs/${jobId}`);
      box.replaceChildren(jobRow(job, async (j) => { await api("POST", `${base}/jobs/${j.id}/cancel`); }));
      if (job.state !== "running") {
        clearInterval(jobTimer);
        document.getElementById("reoptimise").disabled = false;
        render(await api("GET", `${base}/pairs/${pairId}`));
      }
    } catch (e) { clearInterval(jobTimer); showError(e.message); }
  };
  await tick();
  jobTimer = setInterval(tick, 500);
}

async function reoptimise() {
  try {
    document.getElementById("reoptimise").disabled = true;
    const job = await api("POST", `${base}/pairs/${pairId}/fits`, {});
    await watchJob(job.id);
  } catch (e) { document.getElementById("reoptimise").disabled = false; showError(e.message); }
}

async function resumeJobs() {
  const { jobs } = await api("GET", `${base}/jobs?state=running&limit=20`);
  const mine = jobs.find((j) => j.task === "optimise" && (j.params.pairs || []).includes(pairId));
  if (mine) { document.getElementById("reoptimise").disabled = true; await watchJob(mine.id); }
}

function onKey(e) {
  if (e.target.closest("input, textarea, select") || e.ctrlKey || e.metaKey || e.altKey) return;
  const action = { a: () => decide("accept"), r: () => decide("reject"), n: goNext, p: goPrevious }[e.key];
  if (action) { e.preventDefault(); action(); }
}

// The evaluations of trained networks that cover this pair; choosing one shows its flow in the view.
async function loadEvaluations(wanted) {
  const select = document.getElementById("network-evaluation");
  let list = [];
  try { list = (await api("GET", `${base}/evaluations`)).evaluations; } catch (e) { return; }
  select.replaceChildren(el("option", { value: "" }, "none"), ...list.map((x) => el("option", { value: x.name }, `${x.name} (${x.run_name})`)));
  select.addEventListener("change", () => showNetwork(select.value || null));
  if (wanted && list.some((x) => x.name === wanted)) { select.value = wanted; await showNetwork(wanted); }
}

async function showNetwork(name) {
  const scores = [];
  try {
    const d = await api("PUT", `/api/viewer/views/${view.view}/network`, { evaluation: name });
    const n = d.network;
    document.body.dataset.network = n ? n.evaluation : "";
    if (n) {
      const kindName = { gt: "EPE3D", "ego-only": "ego EPE", pseudo: "pseudo EPE" };
      if (n.metrics) scores.push([`network ${kindName[n.metrics.flow_kind] || "EPE"}`, `${fmt(n.metrics.epe3d, 4)} m`]);
      if (n.metrics && n.metrics.mdyn !== undefined && n.metrics.mdyn !== null) scores.push(["network mDyn (AV2)", fmt(n.metrics.mdyn)]);
      if (n.labels) scores.push(["network vs labels", `${fmt(n.labels.epe, 4)} m mean distance over ${n.labels.n} rows`]);
    }
    showError("");
  } catch (e) { showError(e.message); }
  dl("network-scores", scores);
}

(async () => {
  document.getElementById("back").href = `/projects/${encodeURIComponent(project)}`;
  document.getElementById("back").textContent = project;
  document.getElementById("reviewer").value = localStorage.getItem("sfl-reviewer") || "";
  try { // a reviewer account (--users): decisions and edits carry its name
    const { user } = await api("GET", "/api/whoami");
    if (user) {
      const field = document.getElementById("reviewer");
      field.value = user; field.readOnly = true; field.title = "you are logged in as this reviewer";
    }
  } catch (e) { /* an older server: keep the typed name */ }
  document.getElementById("accept").addEventListener("click", () => decide("accept"));
  document.getElementById("reject").addEventListener("click", () => decide("reject"));
  document.getElementById("next").addEventListener("click", goNext);
  document.getElementById("prev").addEventListener("click", goPrevious);
  document.getElementById("reoptimise").addEventListener("click", reoptimise);
  document.getElementById("save-edits").addEventListener("click", saveEdits);
  document.getElementById("discard-edits").addEventListener("click", () => draftAction("DELETE", "draft"));
  document.getElementById("undo-edit").addEventListener("click", () => draftAction("POST", "draft/undo"));
  document.getElementById("redo-edit").addEventListener("click", () => draftAction("POST", "draft/redo"));
  document.addEventListener("keydown", onKey);
  try {
    render(await api("GET", `${base}/pairs/${pairId}`));
    const viewer = await api("GET", "/api/viewer");
    if (viewer.running) {
      // Open this page's own view of its pair (the token kept in this tab reopens it after a
      // reload) and point viser's websocket at it: other pages and reviewers keep theirs.
      view = await api("POST", `${base}/pairs/${pairId}/view`, { view: sessionStorage.getItem(viewKey) });
      sessionStorage.setItem(viewKey, view.view);
      document.body.dataset.view = view.view;
      const host = `${location.hostname}:${viewer.port}`;
      const ws = `${location.protocol === "https:" ? "wss" : "ws"}://${host}${view.path}`;
      document.getElementById("viewer").src = `${location.protocol}//${host}/?websocket=${encodeURIComponent(ws)}`;
      await pollDraft(true);
      setInterval(() => { if (!document.hidden) pollDraft(); }, 1000);
      await loadEvaluations(new URLSearchParams(location.search).get("evaluation"));
    } else {
      document.getElementById("viewer").srcdoc = "<p style='font:14px sans-serif;padding:20px'>The 3D viewer is off on this server.</p>";
    }
    await resumeJobs();
    document.body.dataset.ready = "1";
  } catch (e) { showError(e.message); }
})();
