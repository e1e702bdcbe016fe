// The JSON API from the browser: the session cookie goes by itself, the CSRF token is copied
// from its cookie into the X-CSRF-Token header (double submit). Errors become ApiError with the
// server's message in words.

export class ApiError extends Error {
  constructor(status, detail, data = null) {
    super(detail);
    this.status = status;
    this.data = data; // the JSON answer (e.g. run_id of the run that blocks a 409)
  }
}

function csrfToken() {
  const m = document.cookie.match(/(?:^|;\s*)nmes_csrf=([^;]*)/);
  return m ? decodeURIComponent(m[1]) : "";
}

const LOGIN_PATH = "/api/v1/auth/login";
const LOGIN_WORDS = { 401: "Wrong user name or password", 429: "Too many failed logins" };

const STATUS_WORDS = {
  401: "You are not logged in (or the session expired)",
  403: "Not allowed",
  404: "Not found",
  409: "Not possible now",
  413: "Too large",
  422: "Invalid input",
  429: "Too many attempts",
};

export async function api(method, path, body) {
  const opts = { method, headers: { Accept: "application/json" }, credentials: "same-origin" };
  if (method !== "GET") opts.headers["X-CSRF-Token"] = csrfToken();
  if (body !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  let resp;
  try {
    resp = await fetch(path, opts);
  } catch (err) {
    throw new ApiError(0, `The server cannot be reached (${err.message}).`);
  }
  const text = await resp.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = null; }
  if (!resp.ok) {
    const detail = (data && data.detail) || text || resp.statusText;
    // a failed login is not an expired session: say what went wrong with the form
    if (path === LOGIN_PATH && LOGIN_WORDS[resp.status]) {
      const text401 = resp.status === 401 ? `${LOGIN_WORDS[401]}. Check both and try again.` : `${LOGIN_WORDS[429]}: ${detail}`;
      throw new ApiError(resp.status, text401, data);
    }
    const prefix = STATUS_WORDS[resp.status] || `Error ${resp.status}`;
    throw new ApiError(resp.status, `${prefix}: ${detail}`, data);
  }
  return data;
}

export function showError(err) {
  const box = document.getElementById("flash");
  const msg = err instanceof Error ? err.message : String(err);
  if (!box) { alert(msg); return; }
  box.className = "flash error";
  box.textContent = msg;
  box.hidden = false;
  box.scrollIntoView({ block: "nearest" });
}

export function showInfo(msg) {
  const box = document.getElementById("flash");
  if (!box) return;
  box.className = "flash info";
  box.textContent = msg;
  box.hidden = false;
}

export function clearFlash() {
  const box = document.getElementById("flash");
  if (box) { box.hidden = true; box.textContent = ""; }
}

export function pageData(id = "page-data") {
  const el = document.getElementById(id);
  return el ? JSON.parse(el.textContent) : {};
}

export function fillTemplate(url, obj) {
  return url.replace(/\{(\w+)\}/g, (_, k) => encodeURIComponent(obj && obj[k] !== undefined ? obj[k] : ""));
}

// Only a page of this origin: the server already passes only same-origin paths (login's
// ?next=), and this holds whatever a template or an answer puts in data-next.
export function sameOriginPath(target, fallback = "/patients") {
  let url;
  try { url = new URL(target, window.location.origin); } catch { return fallback; }
  if (url.origin !== window.location.origin || !/^\/(?![\/\\])/.test(target)) return fallback;
  return url.pathname + url.search + url.hash;
}

export function go(next, response) {
  if (!next) return;
  if (next === "reload") window.location.reload();
  else window.location.assign(sameOriginPath(fillTemplate(next, response)));
}

export const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
