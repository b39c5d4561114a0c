// The daemon's JSON API as the page uses it: same origin, authenticated by the session cookie; every request
// that changes something sends the CSRF header the daemon requires (rig/web/auth.py).

export const CSRF_HEADER = "X-Rig-Client";

export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

function loggedOut() {
  // the session cookie is gone or the daemon's token changed: "/" shows the login page
  window.location.assign("/");
}

async function parse(response) {
  if (response.status === 401) {
    loggedOut();
    throw new ApiError(401, "logged out");
  }
  const type = response.headers.get("content-type") || "";
  const body = type.includes("application/json") ? await response.json() : await response.text();
  if (!response.ok) {
    const message = body && body.error ? body.error : `HTTP ${response.status}`;
    throw new ApiError(response.status, message);
  }
  return body;
}

// a daemon that stops answering must not freeze the page's loops; stopping a take drains every camera first
const GET_TIMEOUT_MS = 10_000;
const POST_TIMEOUT_MS = 120_000;
const PREVIEW_TIMEOUT_MS = 5_000;

async function send(method, path, body) {
  const timeout = method === "GET" ? GET_TIMEOUT_MS : POST_TIMEOUT_MS;
  const init = {
    method,
    credentials: "same-origin",
    cache: "no-store",
    headers: {},
    signal: AbortSignal.timeout(timeout),
  };
  if (method !== "GET") init.headers[CSRF_HEADER] = "web";
  if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch (e) {
    throw new ApiError(0, `the daemon does not answer (${e.message})`);
  }
  return parse(response);
}

export const api = {
  get: (path) => send("GET", path),
  post: (path, body) => send("POST", path, body),
  /** The latest colour frame of one camera as a Blob (the daemon serves at most 5 per second per camera). */
  preview(cameraId) {
    return api.blob(`/api/cameras/${encodeURIComponent(cameraId)}/preview.jpg`);
  },
  /** Any image endpoint of the API as a Blob (the wizard's detection previews); errors as ApiError. */
  async blob(path) {
    let response;
    try {
      response = await fetch(path, {
        credentials: "same-origin",
        cache: "no-store",
        signal: AbortSignal.timeout(PREVIEW_TIMEOUT_MS),
      });
    } catch (e) {
      throw new ApiError(0, `the daemon does not answer (${e.message})`);
    }
    if (!response.ok) await parse(response);
    return response.blob();
  },
};
