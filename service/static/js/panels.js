// The readable side of a job: its statistics tables, and the list of recent jobs this
// browser submitted (localStorage: ids only; the API stays the source of truth).

const RECENT_STORAGE = "scanclean.recentJobs";
const RECENT_MAX = 12;

const number = (value, digits = 0) =>
  typeof value === "number"
    ? value.toLocaleString("en-US", { maximumFractionDigits: digits })
    : String(value ?? "–");

function fillTable(table, rows, key) {
  const body = table.tBodies[0];
  body.replaceChildren();
  for (const [name, value, digits] of rows) {
    const row = body.insertRow();
    const th = document.createElement("th");
    th.scope = "row";
    th.textContent = name;
    const td = document.createElement("td");
    td.dataset[key] = name;
    td.textContent = number(value, digits);
    row.append(th, td);
  }
}

/** Fill the statistics panel from a succeeded job (GET /v1/jobs/{id}). */
export function showStats(job) {
  const { counts, timings_ms: t, output_points } = job.stats;
  fillTable(document.getElementById("counts"), [
    ["input", counts.input],
    ["kept", counts.kept],
    ["outlier", counts.outlier],
    ["invalid", counts.invalid],
    ["segments", counts.segments],
    ["output points", output_points],
  ], "count");
  const queue = job.started_at ? Date.parse(job.started_at) - Date.parse(job.created_at) : null;
  fillTable(document.getElementById("timings"), [
    ["queue", queue, 0],
    ["scale", t.scale, 0],
    ["stage 1 (large_scale)", t.large_scale, 0],
    ["stage 2 (small_scale)", t.small_scale, 0],
    ["total", t.total, 0],
  ], "timing");
  const scale = job.resolved_params?.scale ?? {};
  fillTable(document.getElementById("scale"), [
    ["median spacing s̄", scale.spacing, 6],
    ["noise level σ̂", scale.noise, 6],
  ], "scale");
  document.getElementById("resolved").textContent = JSON.stringify(job.resolved_params, null, 2);
  document.getElementById("stats").hidden = false;
}

export function hideStats() {
  document.getElementById("stats").hidden = true;
}

export class RecentJobs {
  constructor(list, onOpen) {
    this.list = list;
    this.onOpen = onOpen;
    this.render();
  }

  load() {
    try {
      return JSON.parse(localStorage.getItem(RECENT_STORAGE) || "[]");
    } catch {
      return [];
    }
  }

  /** Add or update a job ({id, filename, status, created_at}), newest first. */
  remember(job) {
    const entry = { id: job.id, filename: job.input.filename, status: job.status, created: job.created_at };
    const jobs = [entry, ...this.load().filter((j) => j.id !== job.id)].slice(0, RECENT_MAX);
    localStorage.setItem(RECENT_STORAGE, JSON.stringify(jobs));
    this.render();
  }

  render() {
    this.list.replaceChildren();
    const jobs = this.load();
    if (!jobs.length) {
      const li = document.createElement("li");
      li.className = "help";
      li.textContent = "None yet.";
      this.list.append(li);
    }
    for (const job of jobs) {
      const li = document.createElement("li");
      const text = document.createElement("span");
      text.textContent = `${job.filename || "scan"} · ${new Date(job.created).toLocaleTimeString()} `;
      const status = document.createElement("span");
      status.className = "status";
      status.textContent = job.status;
      text.append(status);
      const open = document.createElement("button");
      open.type = "button";
      open.textContent = "Open";
      open.setAttribute("aria-label", `Open job ${job.filename || job.id}`);
      open.addEventListener("click", () => this.onOpen(job.id));
      li.append(text, open);
      this.list.append(li);
    }
  }
}
