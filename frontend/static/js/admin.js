// Admin: device tokens (shown once) and the audit chain check.
import { api, showError } from "./api.js";
import { formBody } from "./app.js";

function showToken(resp) {
  document.getElementById("token-device").textContent = `${resp.name} (device ${resp.id})`;
  document.getElementById("token-value").textContent = resp.token;
  const box = document.getElementById("token-box");
  box.hidden = false;
  box.scrollIntoView({ block: "nearest" });
}

for (const btn of document.querySelectorAll(".token-btn")) {
  btn.addEventListener("click", async () => {
    if (!window.confirm(`Issue a new token for ${btn.dataset.name}? The old token stops working.`)) return;
    try { showToken(await api("POST", btn.dataset.url, {})); } catch (err) { showError(err); }
  });
}

const deviceForm = document.getElementById("device-form");
if (deviceForm) {
  deviceForm.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    try { showToken(await api("POST", "/api/v1/devices", formBody(deviceForm))); deviceForm.reset(); }
    catch (err) { showError(err); }
  });
}

const verify = document.getElementById("verify-chain");
async function check() {
  const out = document.getElementById("chain-result");
  out.textContent = "Checking…";
  try {
    const r = await api("GET", "/api/v1/audit/verify");
    out.className = r.ok ? "banner ok" : "banner warn";
    out.textContent = r.ok ? `The chain is intact: ${r.n_entries} entries verified.`
      : `The chain is BROKEN at entry ${r.first_broken_id}: ${r.reason} (${r.n_entries} entries before it are intact).`;
  } catch (err) { out.textContent = ""; showError(err); }
}
if (verify) { verify.addEventListener("click", check); check(); }
