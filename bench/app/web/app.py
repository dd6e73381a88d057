"""The web application: routes, the safety headers, the error pages and one log line per
request.  Every route is a GET over a ``Source``; the pages' contents are in ``pages``."""

from __future__ import annotations

import logging
import time
from collections.abc import Awaitable, Callable

from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.middleware.base import BaseHTTPMiddleware
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Route

from bench.app.web import pages
from bench.app.web.auth import PasswordFile
from bench.app.web.params import BadInput
from bench.app.web.site import STATIC_TYPES, Web
from bench.app.web.source import Source
from bench.errors import UserInputError

log = logging.getLogger("magbench.web")
# The pages: their own styles and script only, no inline code, images inline (plots), the
# report in a frame of this origin, nothing framing the pages, forms only back to them.
PAGE_CSP = ("default-src 'none'; style-src 'self'; script-src 'self'; img-src 'self' data:; "
            "frame-src 'self'; connect-src 'self'; form-action 'self'; base-uri 'none'; "
            "frame-ancestors 'none'")
# A run report (its own HTML, inline CSS, figures as data: URIs): no script at all, in a
# sandbox, framed only by the run page.
REPORT_CSP = ("default-src 'none'; style-src 'unsafe-inline'; img-src data:; base-uri 'none'; "
              "form-action 'none'; frame-ancestors 'self'; sandbox")


def create_app(source: Source, auth: PasswordFile | None = None) -> Starlette:
    web = Web(source, auth)

    def view(fn: Callable[[Web, Request], Response]) -> Callable[[Request], Awaitable[Response]]:
        async def endpoint(request: Request) -> Response:
            from starlette.concurrency import run_in_threadpool

            return await run_in_threadpool(fn, web, request)  # the store's calls block
        return endpoint

    routes = [Route(path, view(fn), methods=["GET", "HEAD"]) for path, fn in pages.ROUTES]
    routes.append(Route("/static/{name}", view(_static), methods=["GET", "HEAD"]))
    async def guard(request: Request, call_next: Callable[[Request], Awaitable[Response]]
                    ) -> Response:
        start = time.perf_counter()
        request.state.why = ""
        if auth is not None and auth.check(request.headers.get("authorization")) is None:
            response: Response = Response("authentication required\n", 401, {
                "WWW-Authenticate": 'Basic realm="magbench", charset="UTF-8"'})
            request.state.why = "no valid credentials"
        else:
            try:
                response = await call_next(request)
            except Exception as exc:  # a fault of ours: a page that says so, no traceback
                response = _error(web, request, 500, "Server error", "this page could not "
                                  "be made; the server's log says why")
                request.state.why = f"{type(exc).__name__}: {exc}"
        _headers(response, request.url.path)
        why = f": {request.state.why}" if request.state.why else ""
        log.log(logging.ERROR if response.status_code >= 500 else logging.INFO,
                "%s %s %d %.0f ms%s", request.method, _shown(request), response.status_code,
                (time.perf_counter() - start) * 1e3, why)
        return response

    app = Starlette(routes=routes, middleware=[Middleware(BaseHTTPMiddleware, dispatch=guard)],
                    exception_handlers={HTTPException: _http_error(web),
                                        BadInput: _bad_input(web),
                                        UserInputError: _not_found(web)})
    app.state.web = web
    return app


def _shown(request: Request) -> str:
    """The request's path and query as the log shows them: printable, at most 200 chars."""
    text = request.url.path + (f"?{request.url.query}" if request.url.query else "")
    text = "".join(c if c.isprintable() else "?" for c in text)
    return text if len(text) <= 200 else text[:199] + "…"


def _headers(response: Response, path: str) -> None:
    report = path.endswith("/report")
    response.headers.setdefault("Content-Security-Policy", REPORT_CSP if report else PAGE_CSP)
    response.headers["X-Content-Type-Options"] = "nosniff"
    response.headers["Referrer-Policy"] = "no-referrer"
    response.headers["X-Frame-Options"] = "SAMEORIGIN" if report else "DENY"
    response.headers.setdefault("Cache-Control", "no-store")


def _static(web: Web, request: Request) -> Response:
    name = request.path_params["name"]
    if name not in web.static:
        raise HTTPException(404, "no such file")
    return Response(web.static[name], media_type=STATIC_TYPES[name],
                    headers={"Cache-Control": "max-age=3600"})


def _error(web: Web, request: Request, status: int, title: str, why: str) -> Response:
    request.state.why = why
    return web.page("error.html", status, title=title, message=why)


def _http_error(web: Web) -> Callable[[Request, Exception], Response]:
    titles = {404: "Not found", 405: "Not allowed: these pages only read"}

    def handle(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HTTPException)
        why = exc.detail if exc.detail and exc.status_code != 404 or \
            exc.detail != "Not Found" else f"no page {request.url.path}"
        return _error(web, request, exc.status_code,
                      titles.get(exc.status_code, "Bad request"), str(why))
    return handle


def _bad_input(web: Web) -> Callable[[Request, Exception], Response]:
    return lambda request, exc: _error(web, request, 400, "Bad request", str(exc))


def _not_found(web: Web) -> Callable[[Request, Exception], Response]:
    return lambda request, exc: _error(web, request, 404, "Not found", str(exc))
