"""The web app's routes on the daemon: ``/`` (the page, or the login page), ``/?token=`` (log in), ``/logout``,
``/static/...`` (public: the same files as in the repository, no rig data; the login page needs its CSS)."""

from __future__ import annotations

import html
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from rig.web import STATIC_DIR
from rig.web.auth import (
    COOKIE_MAX_AGE_S,
    COOKIE_NAME,
    check_request,
    has_valid_cookie,
    session_value,
    token_matches,
)

# the page loads nothing from elsewhere; previews come in as blob: URLs made from fetched JPEGs
CSP = (
    "default-src 'self'; img-src 'self' blob:; style-src 'self'; script-src 'self'; connect-src 'self'; "
    "frame-ancestors 'none'; base-uri 'none'; form-action 'self'"
)
PAGE_HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",  # the login URL carries the token: never pass it on
    "Cache-Control": "no-store",
}

LOGIN_HTML = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>rigcap: log in</title>
<link rel="icon" href="/static/favicon.svg" type="image/svg+xml">
<link rel="stylesheet" href="/static/css/rig.css">
</head>
<body class="login">
<main class="login-box" id="login">
<h1>rigcap</h1>
<p class="login-problem" id="login-problem">{problem}</p>
<p>This page needs the login link of this daemon. On the capture machine run</p>
<pre>rig web</pre>
<p>and open the link it prints (<code>http://&hellip;/?token=&hellip;</code>), or run <code>rig web --open</code>
there. <code>rig daemon</code> prints the same link when it starts.</p>
<p class="dim">The link carries the daemon's token; this browser then keeps a session cookie for 30 days or until
the token changes.</p>
</main>
</body>
</html>
"""


LOGGED_IN_HTML = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<noscript><meta http-equiv="refresh" content="0; url=/"></noscript>
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>rigcap: logged in</title>
<script src="/static/js/login.js"></script>
<link rel="stylesheet" href="/static/css/rig.css">
</head>
<body class="login">
<main class="login-box" id="logged-in"><h1>rigcap</h1><p>Logged in: <a href="/">open the rig page</a>.</p></main>
</body>
</html>
"""


class _StaticFiles(StaticFiles):
    """The app's files, revalidated on every load (by ETag: cheap), so a daemon upgrade never runs old code."""

    def file_response(self, *args: Any, **kwargs: Any) -> Response:
        response = super().file_response(*args, **kwargs)
        response.headers["Cache-Control"] = "no-cache"
        response.headers["X-Content-Type-Options"] = "nosniff"
        return response


def login_page(problem: str, status_code: int = 401) -> HTMLResponse:
    return HTMLResponse(
        LOGIN_HTML.format(problem=html.escape(problem, quote=False)),
        status_code=status_code,
        headers=PAGE_HEADERS,
    )


def add_web_routes(app: FastAPI, token: str) -> None:
    index_html = (STATIC_DIR / "index.html").read_bytes()
    app.mount("/static", _StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def index(request: Request) -> Response:
        given = request.query_params.get("token")
        if given is not None:
            if not token_matches(given, token):
                return login_page(
                    "That link's token is not this daemon's (it was replaced, or the link is from another "
                    "daemon): run `rig web` again for a fresh link."
                )
            # not a 303: after a navigation that started on another site (a link in a web chat) a redirect
            # still counts as cross-site, and the browser would withhold the SameSite=Strict cookie from `/`
            # (even on reload); this page's own navigation (static/js/login.js: location.replace, which also
            # drops the token's URL from the history) is same-site and carries it
            response = HTMLResponse(LOGGED_IN_HTML, headers=PAGE_HEADERS)
            response.set_cookie(
                COOKIE_NAME,
                session_value(token),
                max_age=COOKIE_MAX_AGE_S,
                path="/",
                httponly=True,
                samesite="strict",
            )
            return response
        if not has_valid_cookie(request, token):
            return login_page("Not logged in.")
        return Response(index_html, media_type="text/html; charset=utf-8", headers=PAGE_HEADERS)

    @app.post("/logout", include_in_schema=False)
    def logout(request: Request) -> Response:
        check_request(request, token)
        response = JSONResponse({"ok": True})
        response.delete_cookie(COOKIE_NAME, path="/", httponly=True, samesite="strict")
        return response
