"""Who may call the daemon: the bearer token (CLI, scripts) or the web page's session cookie.

Rules (docs/web.md, "Security model"):

- ``Authorization: Bearer <token>`` is accepted on every endpoint, as before. A wrong bearer token is refused
  even when a valid cookie comes with it.
- The session cookie (HttpOnly, SameSite=Strict, set by ``GET /?token=...``) carries an HMAC of the token, not
  the token itself; it stays valid across daemon restarts and dies when the token file is replaced.
- A cookie-authenticated request that changes something (any method but GET/HEAD/OPTIONS) must carry
  ``X-Rig-Client: web`` (which no cross-site form or image can send, and which a cross-site ``fetch`` can only
  send after a CORS preflight the daemon never grants), and, when the browser sends ``Origin``, come from the
  daemon's own origin. Otherwise it gets 403.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from urllib.parse import urlsplit

from fastapi import HTTPException, Request

COOKIE_NAME = "rigcap_session"
COOKIE_MAX_AGE_S = 30 * 24 * 3600  # a tablet stays logged in for a month, or until the token changes
CSRF_HEADER = "x-rig-client"
CSRF_VALUE = "web"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

_SESSION_LABEL = b"rigcap web session v1"


def session_value(token: str) -> str:
    """The cookie's value for this daemon token: HMAC-SHA256(token, label), hex."""
    return hmac.new(token.encode("utf-8"), _SESSION_LABEL, hashlib.sha256).hexdigest()


def token_matches(given: str, token: str) -> bool:
    return secrets.compare_digest(given.strip().encode("utf-8"), token.encode("utf-8"))


def has_valid_cookie(request: Request, token: str) -> bool:
    given = request.cookies.get(COOKIE_NAME, "")
    return bool(given) and secrets.compare_digest(given.encode("utf-8"), session_value(token).encode("utf-8"))


def _same_origin(request: Request) -> bool:
    origin = request.headers.get("origin")
    # browsers send Origin on every cross-site POST: its absence means same-site, or no browser at all
    if origin is None:
        return True
    host = request.headers.get("host", "")
    parts = urlsplit(origin)
    return parts.scheme in ("http", "https") and parts.netloc.lower() == host.lower()


def check_request(request: Request, token: str) -> str:
    """Raises HTTPException 401/403 unless the request may go on; returns how it authenticated (bearer|cookie)."""
    header = request.headers.get("authorization")
    if header is not None:
        scheme, _, given = header.partition(" ")
        if scheme.lower() == "bearer" and token_matches(given, token):
            return "bearer"
        raise _unauthorized()
    if not has_valid_cookie(request, token):
        raise _unauthorized()
    if request.method not in SAFE_METHODS:
        if request.headers.get(CSRF_HEADER, "").strip().lower() != CSRF_VALUE:
            raise HTTPException(
                403,
                f"refused: a request authenticated by the web page's cookie must send the header "
                f"`X-Rig-Client: {CSRF_VALUE}` (protection against cross-site requests); the rig page does, "
                "scripts should send `Authorization: Bearer <token>` instead",
            )
        if not _same_origin(request):
            raise HTTPException(
                403,
                f"refused: request from another origin ({request.headers.get('origin')}); only the rig page "
                "served by this daemon may use its cookie",
            )
    return "cookie"


def _unauthorized() -> HTTPException:
    return HTTPException(
        401,
        "missing or wrong bearer token: send `Authorization: Bearer <token>` with the token from the "
        "daemon's state directory (the rig CLI finds it with --state-dir); in a browser, open the link "
        "`rig web` prints",
        headers={"WWW-Authenticate": "Bearer"},
    )
