// Behaviour shared by every page: forms and buttons that call the JSON API (data-api =
// "METHOD /path"), then go to data-next ("reload", or a URL with {field} from the answer).
import { api, clearFlash, go, showError } from "./api.js";

export function formBody(form) {
  const body = {};
  for (const el of form.elements) {
    if (!el.name || el.disabled || el.type === "submit" || el.type === "button") continue;
    if ((el.type === "radio" || el.type === "checkbox") && !el.checked) {
      if (el.type === "checkbox") body[el.name] = false;
      continue;
    }
    const raw = el.value.trim();
    if (el.type === "checkbox") body[el.name] = true;
    else if (raw === "") continue; // omitted: the server's default applies
    else if (el.type === "number" || el.dataset.type === "int") body[el.name] = Number(raw);
    else body[el.name] = raw;
  }
  return body;
}

function bindForm(form) {
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    if (form.dataset.busy) return;
    const [method, path] = form.dataset.api.split(" ");
    const button = form.querySelector("[type=submit]");
    form.dataset.busy = "1";
    if (button) button.disabled = true;
    clearFlash();
    try {
      const resp = await api(method, path, formBody(form));
      form.dispatchEvent(new CustomEvent("api:done", { detail: resp }));
      go(form.dataset.next, resp);
    } catch (err) {
      showError(err);
    } finally {
      delete form.dataset.busy;
      if (button) button.disabled = false;
    }
  });
}

function bindButton(btn) {
  btn.addEventListener("click", async () => {
    if (btn.dataset.confirm && !window.confirm(btn.dataset.confirm)) return;
    const [method, path] = btn.dataset.api.split(" ");
    btn.disabled = true;
    clearFlash();
    try {
      const body = btn.dataset.body ? JSON.parse(btn.dataset.body) : (method === "GET" ? undefined : {});
      const resp = await api(method, path, body);
      btn.dispatchEvent(new CustomEvent("api:done", { detail: resp, bubbles: true }));
      go(btn.dataset.next, resp);
    } catch (err) {
      showError(err);
    } finally {
      btn.disabled = false;
    }
  });
}

document.querySelectorAll("form[data-api]").forEach(bindForm);
document.querySelectorAll("button[data-api]").forEach(bindButton);

const logout = document.getElementById("logout");
if (logout) {
  logout.addEventListener("click", async () => {
    try { await api("POST", "/api/v1/auth/logout", {}); } catch (err) { showError(err); return; }
    window.location.assign("/login");
  });
}

// the session clock of the wizard pages
if (document.getElementById("session-clock")) import("./clock.js");

// job progress bars anywhere on the page
if (document.querySelector(".job-progress")) import("./jobs.js");
