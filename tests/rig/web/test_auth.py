"""The web page's login and cookie rules, against a real daemon over HTTP (no browser): docs/web.md."""

from __future__ import annotations

import json

import httpx

from rig.web import login_link
from rig.web.auth import COOKIE_NAME, session_value
from tests.rig.daemon.conftest import DaemonProc


def _plain(d: DaemonProc) -> httpx.Client:
    """A client with no credentials at all (like a fresh browser)."""
    return httpx.Client(base_url=d.url, timeout=30.0, follow_redirects=False)


def test_login_link_sets_cookie_and_strips_token(daemon: DaemonProc) -> None:
    with _plain(daemon) as c:
        r = c.get("/", params={"token": daemon.token})
        assert r.status_code == 200
        # the page goes on to / itself (location.replace: the token leaves the address bar and the history)
        assert '<script src="/static/js/login.js">' in r.text
        assert 'window.location.replace("/")' in c.get("/static/js/login.js").text
        cookie = r.headers["set-cookie"]
        assert cookie.startswith(f"{COOKIE_NAME}={session_value(daemon.token)};")
        attrs = {a.strip().split("=")[0].lower() for a in cookie.split(";")[1:]}
        assert {"httponly", "samesite", "path", "max-age"} <= attrs
        assert "samesite=strict" in cookie.lower()
        assert daemon.token not in cookie  # the cookie holds an HMAC of the token, not the token
        assert r.headers["referrer-policy"] == "no-referrer"
        # the client now holds the cookie: the page and the API open to it
        page = c.get("/")
        assert page.status_code == 200
        assert '<script type="module" src="/static/js/app.js">' in page.text
        assert "default-src 'self'" in page.headers["content-security-policy"]
        assert page.headers["x-frame-options"] == "DENY"
        status = c.get("/api/status")
        assert status.status_code == 200
        assert status.json()["rig"] == "sim-2cam-test"
        assert c.get("/api/events/history").status_code == 200


def test_missing_or_wrong_token_gets_the_login_page(daemon: DaemonProc) -> None:
    with _plain(daemon) as c:
        r = c.get("/")
        assert r.status_code == 401
        assert "text/html" in r.headers["content-type"]
        assert "rig web" in r.text and "Not logged in." in r.text
        assert "set-cookie" not in r.headers
        bad = c.get("/", params={"token": daemon.token + "x"})
        assert bad.status_code == 401
        assert "not this daemon's" in bad.text
        assert "set-cookie" not in bad.headers
        # a forged cookie (e.g. the raw token, or another daemon's session) opens nothing
        for value in (daemon.token, session_value(daemon.token + "x"), ""):
            c.cookies.set(COOKIE_NAME, value)
            assert c.get("/").status_code == 401
            api = c.get("/api/status")
            assert api.status_code == 401
            assert "rig web" in api.json()["error"]
        c.cookies.clear()
        refused = c.get("/api/status")
        assert refused.status_code == 401
        assert refused.headers["content-type"].startswith("application/json")
        assert "bearer token" in refused.json()["error"]


def test_cookie_posts_need_the_csrf_header(daemon: DaemonProc) -> None:
    with _plain(daemon) as c:
        assert "set-cookie" in c.get("/", params={"token": daemon.token}).headers
        # a cross-site form post could carry the cookie (were it not SameSite) but never a custom header
        r = c.post("/api/stream/start")
        assert r.status_code == 403
        assert "X-Rig-Client: web" in r.json()["error"]
        r = c.post(
            "/api/record/start", content=json.dumps({"take": "x"}), headers={"content-type": "text/plain"}
        )
        assert r.status_code == 403
        # the header from another origin is refused too
        r = c.post("/api/stream/start", headers={"X-Rig-Client": "web", "Origin": "http://evil.example"})
        assert r.status_code == 403
        assert "another origin" in r.json()["error"]
        assert c.get("/api/status").json()["state"] == "idle"  # none of it did anything
        # the page's own request: header and same origin
        ok = c.post("/api/stream/start", headers={"X-Rig-Client": "web", "Origin": daemon.url})
        assert ok.status_code == 200, ok.text
        assert ok.json()["state"] in ("starting", "streaming")
        # log out: the cookie is deleted and no longer works... for this client
        out = c.post("/logout", headers={"X-Rig-Client": "web"})
        assert out.status_code == 200
        assert f"{COOKIE_NAME}=" in out.headers["set-cookie"]
        assert c.get("/api/status").status_code == 401
    # the CLI's bearer token needs no CSRF header, and a wrong bearer is refused even with a valid cookie
    with daemon.client() as api:
        assert api.post("/api/stream/stop").status_code == 200
    with httpx.Client(
        base_url=daemon.url, cookies={COOKIE_NAME: session_value(daemon.token)}, timeout=30.0
    ) as c:
        assert c.get("/api/status").status_code == 200
        assert c.get("/api/status", headers={"Authorization": "Bearer wrong"}).status_code == 401


def test_static_files_are_public_and_confined(daemon: DaemonProc) -> None:
    with _plain(daemon) as c:
        js = c.get("/static/js/app.js")
        assert js.status_code == 200
        assert "javascript" in js.headers["content-type"]  # module scripts need a JavaScript MIME type
        assert js.headers["cache-control"] == "no-cache"  # revalidated: an upgraded daemon serves new code
        again = c.get("/static/js/app.js", headers={"if-none-match": js.headers["etag"]})
        assert again.status_code == 304
        assert c.get("/static/css/rig.css").headers["content-type"].startswith("text/css")
        for sneaky in ("/static/../token", "/static/%2e%2e/%2e%2e/daemon/api.py", "/static/..%2f..%2fcli.py"):
            r = c.get(sneaky)
            assert r.status_code == 404, sneaky
            assert daemon.token not in r.text


def test_rig_web_prints_a_working_link(daemon: DaemonProc) -> None:
    result = daemon.cli("web", "--json")
    assert result.returncode == 0, result.stderr
    link = json.loads(result.stdout)["url"]
    assert link == f"{daemon.url}/?token={daemon.token}"
    with _plain(daemon) as c:
        assert "set-cookie" in c.get(link).headers
        assert c.get("/").status_code == 200
    lan = json.loads(daemon.cli("web", "--json", "--host", "10.0.0.7").stdout)["url"]
    assert lan.startswith("http://10.0.0.7:") and lan.endswith(f"/?token={daemon.token}")
    plain = daemon.cli("web")
    assert plain.returncode == 0 and link in plain.stdout.replace("\n", "")
    # the daemon printed the same link when it started (stdout, beside its state dir)
    out = (daemon.state_dir.parent / "daemon.out").read_text()
    assert link in out


def test_rig_web_without_a_daemon_says_what_to_do(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import os
    import subprocess

    from tests.rig.daemon.conftest import RIG_BIN

    env = {**os.environ, "RIG_STATE_DIR": str(tmp_path / "none")}
    env.pop("RIG_URL", None)
    r = subprocess.run([RIG_BIN, "web"], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 3
    assert "no daemon running" in r.stderr and "rig daemon --config" in r.stderr


def test_login_link_forms() -> None:
    assert login_link("http://127.0.0.1:8765", "a+b/c") == "http://127.0.0.1:8765/?token=a%2Bb%2Fc"
    # a daemon on every interface is linked on loopback, or on the address given for the tablet
    assert login_link("http://0.0.0.0:8765/", "t") == "http://127.0.0.1:8765/?token=t"
    assert (
        login_link("http://0.0.0.0:8765", "t", host="rig-host.local") == "http://rig-host.local:8765/?token=t"
    )
    assert login_link("http://127.0.0.1:8765", "t", host="fe80::1") == "http://[fe80::1]:8765/?token=t"
