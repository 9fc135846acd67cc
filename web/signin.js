// Exchange a token for the session cookie (HttpOnly, SameSite=Strict; set by the server), then go on.
"use strict";

document.getElementById("signin-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  const status = document.getElementById("signin-status");
  const token = document.getElementById("token").value.trim();
  if (!token) { status.textContent = "enter a token"; return; }
  status.textContent = "signing in…";
  try {
    const response = await fetch(`${API}/auth/signin`, {
      method: "POST",
      credentials: "same-origin",
      headers: { ...REQUEST_HEADERS, "Content-Type": "application/json" },
      body: JSON.stringify({ token }),
    });
    const data = await response.json().catch(() => ({}));
    if (!response.ok) {
      status.textContent = response.status === 401 ? "that token is not valid" : `sign-in failed: ${ApiError.text(data)}`;
      status.className = "status error";
      return;
    }
    const role = (data && (data.role || (data.user && data.user.role))) || "";
    try { sessionStorage.setItem("mothership.role", role); localStorage.setItem("mothership.role", role); } catch (e) { /* ignore */ }
    document.getElementById("token").value = "";
    const next = new URLSearchParams(location.search).get("next");
    // Only a page of this site: never follow an absolute URL handed in the query.
    const target = next && /^[\w.-]+\.html(\?[^#]*)?$/.test(next) ? next : (role === "viewer" ? "dashboard.html" : "index.html");
    location.href = target;
  } catch (e) {
    status.textContent = `cannot reach the server: ${e.message}`;
    status.className = "status error";
  }
});
