// The project page: counts, batch jobs with progress (found again after a reload), pairs table.
"use strict";

const project = projectFromPath();
const base = `/api/projects/${encodeURIComponent(project)}`;
const STATUSES = ["new", "labelling", "labelled", "failed", "accepted", "rejected"];
const params = new URLSearchParams(location.hash.slice(1));
const view = {
  sort: params.get("sort") || "quality", desc: params.get("desc") !== "false", offset: Number(params.get("offset") || 0),
  limit: Number(params.get("limit") || 50), status: params.get("status") || "", gt: params.get("gt") || "",
  q: params.get("q") || "", qmax: params.get("qmax") || "", emax: params.get("emax") || "",
};
let polling = null;

function saveView() {
  const p = new URLSearchParams();
  for (const [k, v] of Object.entries(view)) if (v !== "" && v !== null) p.set(k, String(v));
  history.replaceState(null, "", `#${p}`);
}

async function loadSummary(withJobs = true) {
  const s = await api("GET", base);
  document.title = `sfl · ${s.project}`;
  document.getElementById("title").textContent = s.project;
  document.getElementById("path").textContent = s.path;
  const cards = document.getElementById("counts");
  cards.replaceChildren(...STATUSES.map((st) => el("div", {
    class: "card" + (view.status === st ? " active" : ""), "data-status": st,
    onclick: () => { view.status = view.status === st ? "" : st; view.offset = 0; syncFilters(); refresh(); },
  }, el("div", { class: "n" }, s.counts[st]), el("div", { class: "muted" }, st))));
  document.getElementById("means").textContent =
    `${s.pairs} pairs, ${s.with_gt} with ground truth · mean quality ${fmt(s.mean_quality)} m · mean EPE3D ${fmt(s.mean_epe3d)} m (ground truth, ${s.scored_gt} scored) · ` +
    (s.with_ego ? `mean ego EPE ${fmt(s.mean_ego_epe3d)} m (${s.scored_ego} of ${s.with_ego} pairs with ego-motion-only flow) · ` : "") +
    (s.with_pseudo ? `mean pseudo EPE ${fmt(s.mean_pseudo_epe3d)} m (${s.scored_pseudo} of ${s.with_pseudo} pairs with pseudo-labels) · ` : "") +
    (s.mdyn === null || s.mdyn === undefined ? "" : `mDyn ${fmt(s.mdyn)} (AV2 challenge, pooled) · `) +
    `${s.reviews} reviews · ${s.exports} exports`;
  const pending = s.counts.new + s.counts.failed;
  document.getElementById("pending-count").textContent = `${pending} pending (new or failed)`;
  document.getElementById("label-pending").disabled = pending === 0;
  document.getElementById("review-next").disabled = s.next_review === null;
  document.getElementById("review-next").dataset.pair = s.next_review || "";
  if (withJobs) renderJobs(s.jobs_running);
  return s;
}

function renderJobs(running) {
  const box = document.getElementById("jobs");
  box.replaceChildren(...running.map((j) => jobRow(j, cancelJob)));
  if (running.length && !polling) polling = setInterval(pollJobs, 500);
}

async function pollJobs() {
  try {
    const { jobs } = await api("GET", `${base}/jobs?limit=20`);
    const running = jobs.filter((j) => j.state === "running");
    const box = document.getElementById("jobs");
    const shown = [...box.querySelectorAll(".job")].map((n) => Number(n.dataset.job));
    const finished = jobs.filter((j) => shown.includes(j.id) && j.state !== "running");
    box.replaceChildren(...running.concat(finished).map((j) => jobRow(j, cancelJob)));
    for (const j of finished) {
      const what = { label: "auto-label", optimise: "re-optimise", export: "export" }[j.task] || j.task;
      showNotice(`${what} #${j.id} ${j.state}: ${j.message || ""}`);
    }
    if (!running.length) {
      clearInterval(polling); polling = null;
      await loadSummary(false); await loadPairs(); await loadExports();
    }
  } catch (e) { showError(e.message); }
}

async function cancelJob(job) {
  try { await api("POST", `${base}/jobs/${job.id}/cancel`); await pollJobs(); } catch (e) { showError(e.message); }
}

async function startJob(url, body) {
  showError("");
  try {
    const job = await api("POST", url, body);
    document.getElementById("jobs").prepend(jobRow(job, cancelJob));
    if (!polling) polling = setInterval(pollJobs, 500);
  } catch (e) { showError(e.message); }
}

async function loadExports() {
  const { exports } = await api("GET", `${base}/exports`);
  const box = document.getElementById("exports");
  box.replaceChildren(...exports.slice(0, 5).map((x) => el("div", { "data-export": x.id },
    `export #${x.id}: ${x.n_samples} samples of ${x.n_pairs} pairs (${x.format}) in ${x.path}`)));
}

async function loadTraining() {
  const [{ runs }, { evaluations }] = await Promise.all([api("GET", `${base}/runs`), api("GET", `${base}/evaluations`)]);
  const runBody = document.getElementById("runs");
  runBody.replaceChildren(...runs.map((r) => el("tr", { "data-run": r.name },
    el("td", {}, r.name), el("td", {}, r.status || "–"), el("td", { class: "num" }, `${r.epochs_done ?? "–"} / ${r.epochs ?? "–"}`),
    el("td", { class: "num" }, r.best_epoch ?? "–"), el("td", { class: "num" }, fmt(r.best_val && r.best_val.epe3d, 4)),
    el("td", { class: "num" }, fmt(r.best_val && r.best_val.mdyn)), el("td", { class: "num" }, fmt(r.train_loss, 4)),
    el("td", { class: "num" }, fmt(r.samples_per_s, 1)), el("td", { class: "num" }, r.n_parameters ?? "–"),
    el("td", {}, r.has_plot ? el("a", { href: `${base}/runs/${encodeURIComponent(r.name)}/plot.png`, target: "_blank" },
      el("img", { src: `${base}/runs/${encodeURIComponent(r.name)}/plot.png`, alt: `plot of ${r.name}`, class: "run-plot" })) : "–"))));
  if (!runs.length) runBody.append(el("tr", {}, el("td", { colspan: "10", class: "muted" }, "No training run in this project's runs/ folder.")));
  const evBody = document.getElementById("evaluations");
  evBody.replaceChildren(...evaluations.map((x) => el("tr", { class: "evaluation-row", "data-evaluation": x.name, onclick: () => showEvaluation(x.name) },
    el("td", {}, el("a", { href: "#", onclick: (e) => e.preventDefault() }, x.name)), el("td", {}, `${x.run_name} (${x.checkpoint})`),
    el("td", { class: "num" }, x.pairs), el("td", { class: "num" }, fmt(x.summary && x.summary.epe3d, 4)),
    el("td", { class: "num" }, fmt(x.summary && x.summary.mdyn)),
    el("td", { class: "num" }, fmt(x.label_summary && x.label_summary.mean_epe, 4)),
    el("td", { class: "muted" }, (x.created_at || "").replace("T", " ").slice(0, 19)))));
  if (!evaluations.length) evBody.append(el("tr", {}, el("td", { colspan: "7", class: "muted" }, "No evaluation yet.")));
}

// One evaluation's pairs, each a link to the review page with the network's flow in the 3D view.
async function showEvaluation(name) {
  const report = await api("GET", `${base}/evaluations/${encodeURIComponent(name)}`);
  const box = document.getElementById("evaluation-pairs");
  const kindName = { gt: "EPE3D", "ego-only": "ego EPE", pseudo: "pseudo EPE" };
  box.replaceChildren(el("h3", {}, `${name}: ${report.pairs.length} pairs (run ${report.run_name}, ${report.checkpoint})`),
    el("table", {}, el("thead", {}, el("tr", {}, el("th", {}, "pair"), el("th", {}, "network vs the pair's flow"),
      el("th", { class: "num" }, "mDyn"), el("th", { class: "num" }, "vs labels (m)"), el("th", { class: "num" }, "s"))),
    el("tbody", {}, ...report.pairs.map((p) => el("tr", { "data-pair": p.pair_id },
      el("td", {}, el("a", { href: `/projects/${encodeURIComponent(project)}/pairs/${p.pair_id}?evaluation=${encodeURIComponent(name)}` },
        `${p.pair_id} ${p.name}`)),
      el("td", {}, p.metrics ? `${kindName[p.flow_kind] || "EPE"} ${fmt(p.metrics.epe3d, 4)} m` : "no flow"),
      el("td", { class: "num" }, fmt(p.metrics && p.metrics.mdyn)),
      el("td", { class: "num" }, fmt(p.labels && p.labels.epe, 4)), el("td", { class: "num" }, fmt(p.seconds, 2)))))));
}

function syncFilters() {
  document.getElementById("f-status").value = view.status;
  document.getElementById("f-gt").value = view.gt;
  document.getElementById("f-name").value = view.q;
  document.getElementById("f-qmax").value = view.qmax;
  document.getElementById("f-emax").value = view.emax;
  document.getElementById("f-limit").value = String(view.limit);
  for (const th of document.querySelectorAll("th.sortable")) {
    const active = th.dataset.sort === view.sort;
    th.textContent = th.textContent.replace(/ [▲▼]$/, "") + (active ? (view.desc ? " ▼" : " ▲") : "");
  }
  for (const c of document.querySelectorAll(".card")) c.classList.toggle("active", c.dataset.status === view.status);
}

// A pair's EPE is against its own flow: ground truth, ego-motion-only flow ("ego EPE") or someone's
// pseudo-labels ("pseudo EPE"); the flow column says which.
const FLOW_NAMES = { gt: "gt", "ego-only": "ego", pseudo: "pseudo", none: "" };
const FLOW_TITLES = { gt: "ground truth", "ego-only": "ego-motion-only flow: its EPE is an ego EPE, wrong on moving objects",
  pseudo: "someone's pseudo-labels: its EPE is agreement, not accuracy" };

async function loadPairs() {
  const p = new URLSearchParams({ sort: view.sort, desc: String(view.desc), limit: String(view.limit), offset: String(view.offset) });
  if (view.status) p.set("status", view.status);
  if (view.gt) p.set("has_gt", view.gt);
  if (view.q) p.set("q", view.q);
  if (view.qmax) p.set("quality_max", view.qmax);
  if (view.emax) p.set("epe_max", view.emax);
  const page = await api("GET", `${base}/pairs?${p}`);
  const body = document.getElementById("pairs");
  body.replaceChildren(...page.items.map((r) => el("tr", { class: "row", "data-pair": r.id },
    el("td", { class: "num" }, r.id),
    el("td", {}, el("a", { class: "pair", href: `/projects/${encodeURIComponent(project)}/pairs/${r.id}` }, r.name)),
    el("td", {}, el("span", { class: `badge ${r.status}` }, r.status),
      r.ego_flag ? el("span", { class: "badge ego-flag", title: r.ego_flag }, "check poses") : ""),
    el("td", { class: "num" }, fmt(r.quality)), el("td", { class: "num" }, fmt(r.epe3d)),
    el("td", { class: "num" }, fmt(r.mdyn)),
    el("td", { class: "flow-kind", title: FLOW_TITLES[r.flow_kind] || "" }, FLOW_NAMES[r.flow_kind] ?? r.flow_kind),
    el("td", { class: "muted" }, r.preset),
    el("td", { class: "muted" }, (r.updated_at || "").replace("T", " ").slice(0, 19)))));
  if (!page.items.length) body.append(el("tr", {}, el("td", { colspan: "9", class: "muted" }, "No pair matches.")));
  const pages = Math.max(1, Math.ceil(page.total / view.limit));
  document.getElementById("total").textContent = `(${page.total} matching)`;
  document.getElementById("page").textContent = `page ${Math.floor(view.offset / view.limit) + 1} of ${pages}`;
  document.getElementById("prev-page").disabled = view.offset === 0;
  document.getElementById("next-page").disabled = view.offset + view.limit >= page.total;
  saveView();
}

async function refresh() {
  try { await loadPairs(); showError(""); } catch (e) { showError(e.message); }
}

function setup() {
  const statusSel = document.getElementById("f-status");
  for (const s of STATUSES) statusSel.append(el("option", { value: s }, s));
  const now = new Date().toISOString().replace(/[-:]/g, "").replace("T", "-").slice(0, 15);
  document.getElementById("export-name").value = `export-${now}`;
  const onFilter = (key, id) => document.getElementById(id).addEventListener("change", (e) => {
    view[key] = e.target.value; view.offset = 0; syncFilters(); refresh();
  });
  onFilter("status", "f-status"); onFilter("gt", "f-gt"); onFilter("q", "f-name");
  onFilter("qmax", "f-qmax"); onFilter("emax", "f-emax");
  document.getElementById("f-limit").addEventListener("change", (e) => { view.limit = Number(e.target.value); view.offset = 0; refresh(); });
  for (const th of document.querySelectorAll("th.sortable")) th.addEventListener("click", () => {
    if (view.sort === th.dataset.sort) view.desc = !view.desc; else { view.sort = th.dataset.sort; view.desc = th.dataset.sort === "quality" || th.dataset.sort === "epe"; }
    view.offset = 0; syncFilters(); refresh();
  });
  document.getElementById("prev-page").addEventListener("click", () => { view.offset = Math.max(0, view.offset - view.limit); refresh(); });
  document.getElementById("next-page").addEventListener("click", () => { view.offset += view.limit; refresh(); });
  document.getElementById("label-pending").addEventListener("click", () => startJob(`${base}/jobs/label`, {}));
  document.getElementById("export-approved").addEventListener("click", () => startJob(`${base}/exports`, {
    name: document.getElementById("export-name").value.trim(),
    variants: Number(document.getElementById("export-variants").value),
    format: document.getElementById("export-format").value,
  }));
  document.getElementById("review-next").addEventListener("click", (e) => {
    const id = e.target.dataset.pair;
    if (id) location.href = `/projects/${encodeURIComponent(project)}/pairs/${id}`;
  });
  syncFilters();
}

(async () => {
  setup();
  try {
    await loadSummary();
    await Promise.all([loadPairs(), loadExports(), loadTraining()]);
    document.body.dataset.ready = "1";
  } catch (e) { showError(e.message); }
})();
