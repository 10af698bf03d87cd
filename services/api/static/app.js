// corridor dashboard: asks for a token once (kept in sessionStorage, sent as a bearer header, never in a URL),
// loads server-rendered fragments into #main, and fetches media (videos, images) with the header as blobs.
"use strict";
const KEY = "corridor-token";
const main = document.getElementById("main");
const form = document.getElementById("token-form");

function token() { return sessionStorage.getItem(KEY); }

async function api(url, options = {}) {
  const headers = Object.assign({}, options.headers || {}, { Authorization: "Bearer " + token() });
  const response = await fetch(url, Object.assign({}, options, { headers }));
  if (response.status === 401) { sessionStorage.removeItem(KEY); askToken("that token was refused"); throw new Error("401"); }
  return response;
}

function askToken(reason) {
  form.hidden = false;
  document.getElementById("token-reason").textContent = reason || "";
  main.innerHTML = "";
}

let timer = null;
async function show() {
  clearTimeout(timer);
  if (!token()) { askToken("enter a token to see the dashboard"); return; }
  form.hidden = true;
  const route = location.hash.slice(1) || "models";
  const response = await api("/ui/fragments/" + route);
  main.innerHTML = await response.text();
  for (const a of document.querySelectorAll("nav a")) a.classList.toggle("active", route.startsWith(a.hash.slice(1)));
  hydrate(main);
  if (main.querySelector("[data-poll]")) timer = setTimeout(show, 2000);  // live progress of running jobs
}

function hydrate(root) {
  for (const el of root.querySelectorAll("[data-src]")) {  // media with the bearer header, as object URLs
    api(el.dataset.src).then((r) => r.blob()).then((b) => { el.src = URL.createObjectURL(b); });
  }
  for (const button of root.querySelectorAll("[data-cancel]")) {
    button.onclick = async () => { await api(button.dataset.cancel, { method: "DELETE" }); show(); };
  }
  for (const f of root.querySelectorAll("form[data-post]")) {
    f.onsubmit = async (event) => {
      event.preventDefault();
      const body = {};
      for (const [k, v] of new FormData(f)) body[k] = f.elements[k].type === "number" ? Number(v) : v;
      const r = await api(f.dataset.post, { method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
      f.querySelector(".result").textContent = r.ok ? "submitted" : (await r.text());
      if (r.ok) setTimeout(show, 500);
    };
  }
}

form.onsubmit = (event) => {
  event.preventDefault();
  sessionStorage.setItem(KEY, document.getElementById("token").value.trim());
  document.getElementById("token").value = "";
  show();
};
window.addEventListener("hashchange", show);
show();
