"""The status page at ``/``: server-rendered HTML with a little inline script (no build step).

The page itself holds no job data. Its script asks for the token once, keeps it in the
browser's ``sessionStorage`` and reads the same ``/v1`` API as any client (every request
carries ``Authorization: Bearer``): jobs with progress bars, throughput, ETA, failures, and the
latest contact sheet of each job (``contact_sheet.png``, made by ``synth.preview``).
"""

from __future__ import annotations

import html

PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>synth: rendering service</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
 body {{ font: 14px system-ui, sans-serif; margin: 1.5em; color: #222; }}
 table {{ border-collapse: collapse; width: 100%; }}
 th, td {{ text-align: left; padding: 4px 8px; border-bottom: 1px solid #ddd; vertical-align: top; }}
 progress {{ width: 14em; }}
 .state-done {{ color: #080; }} .state-failed {{ color: #b00; }} .state-cancelled {{ color: #888; }}
 .failures {{ color: #b00; max-width: 30em; }}
 img.sheet {{ max-width: 480px; display: block; }}
 #login {{ margin: 1em 0; }} #msg {{ color: #b00; }}
</style></head>
<body>
<h1>synth rendering service</h1>
<p>Jobs under <code>{root}</code>; at most {max_running} running at once, {max_queued} queued,
{max_frames} frames per job.</p>
<form id="login" hidden>
 <label>Token <input id="token" type="password" autocomplete="off" size="50"></label>
 <button id="save" type="submit">Use token</button> <span id="msg"></span>
 <div><small>The token is in the file the server printed at start (mode 0600); it is kept in this tab's
 session storage only.</small></div>
</form>
<table id="jobs" hidden>
 <thead><tr><th>job</th><th>spec</th><th>state</th><th>progress</th><th>frames/s</th><th>ETA</th>
 <th>failures</th><th>contact sheet</th></tr></thead>
 <tbody></tbody>
</table>
<p id="updated"></p>
<script>
"use strict";
const KEY = "synth_token";
const sheets = {{}};
function token() {{ return sessionStorage.getItem(KEY); }}
// the form's message ("token refused") stays until the next token is tried: the polling
// refresh shows the form again without touching it
function showLogin(message) {{
  document.getElementById("login").hidden = false;
  document.getElementById("jobs").hidden = true;
  if (message !== undefined) {{ document.getElementById("msg").textContent = message; }}
}}
document.getElementById("login").addEventListener("submit", (ev) => {{
  ev.preventDefault();
  sessionStorage.setItem(KEY, document.getElementById("token").value.trim());
  document.getElementById("login").hidden = true;
  document.getElementById("msg").textContent = "";
  refresh();
}});
async function api(path, asBlob) {{
  const r = await fetch(path, {{ headers: {{ "Authorization": "Bearer " + token() }} }});
  if (r.status === 401) {{ throw new Error("401"); }}
  if (!r.ok) {{ throw new Error(path + ": HTTP " + r.status); }}
  return asBlob ? r.blob() : r.json();
}}
function cell(tr, cls, text) {{
  let td = tr.querySelector("td." + cls);
  if (!td) {{ td = document.createElement("td"); td.className = cls; tr.appendChild(td); }}
  if (text !== undefined && td.textContent !== text) {{ td.textContent = text; }}
  return td;
}}
function fmt(x, digits) {{ return x === null || x === undefined ? "-" : Number(x).toFixed(digits); }}
async function showSheet(job, td) {{
  const key = job.id + ":" + job.state + ":" + job.frames_done;
  if (!job.contact_sheet || sheets[job.id] === key) {{ return; }}
  sheets[job.id] = key;
  const blob = await api("/v1/jobs/" + encodeURIComponent(job.id) + "/files/" + job.contact_sheet, true);
  let img = td.querySelector("img.sheet");
  if (!img) {{ img = document.createElement("img"); img.className = "sheet"; img.alt = "contact sheet"; td.appendChild(img); }}
  const old = img.src;
  img.src = URL.createObjectURL(blob);
  if (old) {{ URL.revokeObjectURL(old); }}
}}
async function refresh() {{
  if (!token()) {{ showLogin(); return; }}
  let data;
  try {{ data = await api("/v1/jobs"); }}
  catch (e) {{
    if (e.message === "401") {{ sessionStorage.removeItem(KEY); showLogin("token refused"); return; }}
    document.getElementById("updated").textContent = "error: " + e.message; return;
  }}
  document.getElementById("jobs").hidden = false;
  const body = document.querySelector("#jobs tbody");
  for (const job of data.jobs.slice().reverse()) {{
    let tr = body.querySelector('tr[data-job="' + job.id + '"]');
    if (!tr) {{ tr = document.createElement("tr"); tr.dataset.job = job.id; body.appendChild(tr); }}
    tr.dataset.state = job.state;
    cell(tr, "id", job.id); cell(tr, "spec", job.spec);
    cell(tr, "state", job.state).className = "state state-" + job.state;
    const td = cell(tr, "progress");
    let bar = td.querySelector("progress");
    if (!bar) {{ bar = document.createElement("progress"); td.appendChild(bar);
                td.appendChild(document.createElement("span")); }}
    bar.max = Math.max(job.frames_total, 1); bar.value = job.frames_done;
    td.querySelector("span").textContent = " " + job.frames_done + " / " + job.frames_total;
    cell(tr, "fps", fmt(job.frames_per_second, 2));
    cell(tr, "eta", job.eta_seconds === null ? "-" : fmt(job.eta_seconds, 0) + " s");
    cell(tr, "failures", (job.failures || []).join("; "));
    const sheetTd = cell(tr, "sheet");
    showSheet(job, sheetTd).catch((e) => {{ sheets[job.id] = undefined; }});
  }}
  document.getElementById("updated").textContent = "updated " + new Date().toLocaleTimeString();
}}
refresh();
// ?refresh=MS sets the polling interval (default 1 s, at least 100 ms)
const every = Math.max(100, parseInt(new URLSearchParams(location.search).get("refresh") || "1000", 10) || 1000);
setInterval(refresh, every);
</script>
</body></html>
"""


def render_page(cfg) -> str:
    lim = cfg.limits
    return PAGE.format(root=html.escape(str(cfg.root)), max_running=cfg.max_running, max_queued=lim.max_queued,
                       max_frames=lim.max_frames_per_job)
