// corridor dashboard: asks for a token once (kept in sessionStorage, sent as a bearer header, never in a URL),
// loads server-rendered fragments into #main, fetches media (videos, images) with the header as blobs, and shows
// every error the server answers as a readable message.
"use strict";
const KEY = "corridor-token";
const PAGES = ["models", "evaluations", "schedules", "datasets", "jobs", "attention"];
const main = document.getElementById("main");
const form = document.getElementById("token-form");
const logout = document.getElementById("logout");

function token() { return sessionStorage.getItem(KEY); }

const ANSWER_MS = 120000;  // a request unanswered this long fails as "the server did not answer" (a hung server stops no poll silently)
async function api(url, options = {}) {
  const headers = Object.assign({}, options.headers || {}, { Authorization: "Bearer " + token() });
  const response = await fetch(url, Object.assign({ signal: AbortSignal.timeout(ANSWER_MS) }, options, { headers }));
  if (response.status === 401) { sessionStorage.removeItem(KEY); askToken("that token was refused"); throw new Error("401"); }
  return response;
}

function askToken(reason) {
  clearTimeout(timer);  // no refresh, and no load still on its way, writes the page again
  shown++;
  form.hidden = false;
  logout.hidden = true;
  document.getElementById("token-reason").textContent = reason || "";
  main.innerHTML = "";
}

function text(s) { const el = document.createElement("span"); el.textContent = s; return el.innerHTML; }

// An error response as HTML: the message, or each {loc, msg} of a 422 as "field: message".
async function errorHtml(response, title) {
  let detail = response.statusText;
  try { detail = (await response.json()).detail; } catch (e) { /* not JSON: the status text */ }
  const items = Array.isArray(detail)
    ? "<ul>" + detail.map((d) => `<li><b>${text(d.loc.filter((l) => l !== "body").join(".") || "request")}</b>: ${text(d.msg)}</li>`).join("") + "</ul>"
    : `<p>${text(String(detail))}</p>`;
  return `<div class="error-box"><b>${text(title)}</b> (${response.status})${items}</div>`;
}

// A page's live parts ([data-live]: tables, states, progress) are what a refresh replaces while its jobs run
// ([data-poll]); its forms stay as the user left them, half-typed values, selections and result messages
// included, and only their choices are brought up to date.
let timer = null;
let shown = 0;  // which call of show() may still write #main: only the latest (an older, slower fragment is dropped)
const POLL_MS = 1000;
const RETRY_MS = 3000;  // after a refresh the server did not answer
async function show(refresh = false) {
  clearTimeout(timer);
  const mine = ++shown;
  if (!token()) { askToken("enter a token to see the dashboard"); return; }
  form.hidden = true;
  logout.hidden = false;
  const route = location.hash.slice(1) || "models";
  for (const a of document.querySelectorAll("nav a[href^='#']")) a.classList.toggle("active", route.split("/")[0] === a.hash.slice(1));
  // a page, or one of its items (a dataset's name, a job's id): never a path of its own ("models/../../v1/...")
  if (!PAGES.includes(route.split("/")[0]) || !/^[a-z]+(\/[a-z0-9][a-z0-9_-]{0,63})?$/.test(route)) {
    main.innerHTML = `<div class="error-box"><b>There is no page "${text(route)}".</b> <p>Pages: ` +
      PAGES.map((p) => `<a href="#${p}">${p}</a>`).join(", ") + "</p></div>";
    return;
  }
  // a refresh that fails keeps the page under a notice and tries again; a new page that fails is the error
  const failed = (html, retry) => {
    main.querySelector(".stale")?.remove();
    if (refresh) main.insertAdjacentHTML("afterbegin", `<div class="stale">${html}</div>`);
    else main.innerHTML = html;
    if (refresh || retry) timer = setTimeout(() => show(refresh), RETRY_MS);
  };
  let response, html;
  try {
    response = await api("/ui/fragments/" + route);
    html = response.ok ? await response.text() : await errorHtml(response, `"${route}" cannot be shown`);
  } catch (error) {
    if (error.message === "401" || mine !== shown) return;  // asked for a token again, or the user moved on
    failed(`<div class="error-box"><b>the server did not answer</b> <p>${text(String(error))}; trying again</p></div>`, true);
    return;
  }
  if (mine !== shown) return;  // the user moved on while this page loaded
  if (!response.ok) { failed(html, false); return; }
  main.querySelector(".stale")?.remove();
  const page = document.createElement("template");
  page.innerHTML = html;
  const polls = page.content.querySelector("[data-poll]") !== null;
  const now = [...main.querySelectorAll("[data-live]")], next = [...page.content.querySelectorAll("[data-live]")];
  if (refresh && now.length > 0 && now.length === next.length) {
    refreshChoices(page.content);
    now.forEach((el, i) => { el.replaceWith(next[i]); hydrate(next[i]); });
  } else {
    main.replaceChildren(page.content);
    hydrate(main);
  }
  if (polls) timer = setTimeout(() => show(true), POLL_MS);  // live progress of running jobs
}

// A refresh brings the forms' choices up to date (the dataset a rollout has just begun), keeping each selection.
function refreshChoices(next) {
  const key = (select) => select.closest("form").getAttribute("data-post") + " " + select.name;
  const fresh = new Map([...next.querySelectorAll("form[data-post] select[name]")].map((el) => [key(el), el]));
  for (const select of main.querySelectorAll("form[data-post] select[name]")) {
    const update = fresh.get(key(select));
    if (!update || update.innerHTML === select.innerHTML) continue;
    const chosen = select.value;
    select.innerHTML = update.innerHTML;
    if ([...select.options].some((o) => o.value === chosen)) select.value = chosen;
  }
}

// Where a control's message goes: a form outside the live parts has its own .result; a control inside one
// (which a refresh replaces) gets one slot after it, so a later answer replaces the earlier one.
function slotFor(control, key) {
  const live = control.closest("[data-live]");
  if (!live) return control.querySelector(".result");
  let slot = [...main.querySelectorAll(".result[data-for]")].find((el) => el.dataset.for === key);
  if (!slot) {
    slot = document.createElement("div");
    slot.className = "result";
    slot.setAttribute("role", "status");
    slot.dataset.for = key;
    live.after(slot);
  }
  return slot;
}

// A control's request, its button disabled until the answer (a double click sends one); null when the server
// did not answer, which ``slot`` then says. The slot is found before the request: a refresh meanwhile may
// replace the live part the control was in.
async function send(control, slot, url, options) {
  const button = control.tagName === "FORM" ? control.querySelector("button") : control;
  button.disabled = true;
  try {
    return await api(url, options);
  } catch (error) {
    if (error.message !== "401") slot.innerHTML = `<div class="error-box"><b>the server did not answer</b> <p>${text(String(error))}</p></div>`;
    return null;
  } finally {
    button.disabled = false;
  }
}

// After a control's answer: refresh the page it was used on, unless the user has gone to another meanwhile
// (that page is drawn whole by its hashchange; a refresh would put this page's live parts into it).
function refreshFrom(route) { if (location.hash === route) show(true); }

function hydrate(root) {
  for (const el of root.querySelectorAll("[data-src]")) {  // media with the bearer header, as object URLs
    api(el.dataset.src, { signal: null }).then(async (r) => {  // no time limit: a video may take long to come
      if (r.ok) { el.src = URL.createObjectURL(await r.blob()); return; }
      el.insertAdjacentHTML("afterend", await errorHtml(r, `${el.dataset.src} cannot be shown`));
      el.remove();
    }).catch((error) => {  // 401: asked for a token again; anything else, the fetch or the download failed
      if (error.message === "401" || !el.isConnected) return;
      el.insertAdjacentHTML("afterend", `<div class="error-box"><b>the server did not answer</b> <p>${text(String(error))}</p></div>`);
      el.remove();
    });
  }
  for (const button of root.querySelectorAll("[data-cancel], [data-delete]")) {
    button.onclick = async () => {
      const url = button.dataset.cancel || button.dataset.delete, slot = slotFor(button, url), route = location.hash;
      const r = await send(button, slot, url, { method: "DELETE" });
      if (r === null) return;
      slot.innerHTML = r.ok ? "" : await errorHtml(r, "refused");
      if (r.ok) refreshFrom(route);
    };
  }
  for (const f of root.querySelectorAll("form[data-post]")) {
    f.onsubmit = async (event) => {
      event.preventDefault();
      const body = {};
      for (const [k, v] of new FormData(f)) {
        if (v === "") continue;  // an empty optional field: the server's default
        body[k] = f.elements[k].type === "number" ? Number(v) : v;
      }
      // getAttribute: a form's named controls shadow its properties (an input named "dataset" is form.dataset)
      const url = f.getAttribute("data-post"), slot = slotFor(f, url), route = location.hash;
      const r = await send(f, slot, url, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
      if (r === null) return;
      slot.innerHTML = r.ok ? "submitted" : await errorHtml(r, "not submitted");
      if (r.ok) { clearTimeout(timer); timer = setTimeout(() => refreshFrom(route), 500); }  // the timer: logging out stops it
    };
  }
}

form.onsubmit = (event) => {
  event.preventDefault();
  sessionStorage.setItem(KEY, document.getElementById("token").value.trim());
  document.getElementById("token").value = "";
  show();
};
logout.onclick = () => { sessionStorage.removeItem(KEY); askToken("logged out: the token is gone from this tab"); };
window.addEventListener("hashchange", () => show());  // a new page: drawn whole
show();
