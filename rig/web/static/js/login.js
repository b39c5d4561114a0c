// Served with the login response (which set the session cookie): go on to the rig page, replacing the
// login URL (it carries the token) in the browser's history. A navigation this page starts is same-site, so
// the SameSite=Strict cookie goes with it even when the link was opened from another site.
window.location.replace("/");
