"""The pages: what each one reads from the source and hands its template."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlencode

from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import Response

from bench.app.web import params
from bench.app.web.params import BadInput
from bench.app.web.report_cache import Thinned
from bench.outcomes import RUN_STATUSES, RUN_VERDICTS
from bench.store import Run, StoredCertificate

if TYPE_CHECKING:
    from bench.app.web.site import Web

APPROVED = "approved/"  # bench.app.certificate_commands.APPROVED, without its imports


def index(web: Web, request: Request) -> Response:
    _, total = web.source.find_runs(params.RunFilter(), 0, 1)
    certs = web.source.certificates()
    drafts = sum(c.item.state == "draft" for c in certs)
    return web.page("index.html", runs=total, certificates=len(certs), drafts=drafts,
                    benches=len(web.source.stations()))


def runs(web: Web, request: Request) -> Response:
    where, page = params.run_filter(request.query_params)
    found, total = web.source.find_runs(where, (page - 1) * params.PAGE_SIZE,
                                        params.PAGE_SIZE)
    pages = max(1, math.ceil(total / params.PAGE_SIZE))
    if page > pages:
        raise HTTPException(404, f"page {page} is past the last page ({pages}) of these runs")
    chosen = {k: v for k in params.FILTERS if (v := getattr(where, k)) is not None}

    def link(n: int) -> str:
        return "/runs?" + urlencode({**chosen, "page": n})
    return web.page("runs.html", runs=found, total=total, page=page, pages=pages,
                    chosen=chosen, link=link, stations=web.source.stations(),
                    procedures=web.source.procedures(),
                    statuses=[str(s) for s in RUN_STATUSES],
                    verdicts=[str(v) for v in RUN_VERDICTS], refresh=True)


def _run(web: Web, request: Request) -> tuple[Any, Any]:
    station, key = params.run_key(request.path_params["uid"])
    return web.source.run(station, key)


def run(web: Web, request: Request) -> Response:
    reader, filed = _run(web, request)
    r: Run = filed.item
    key = _state(reader, r)
    checked = web.checks.get(key, r.sample_count, lambda: web.source.integrity(reader, r))
    return web.page("run.html", station=filed.station, run=r, checked=checked,
                    stride=Thinned(reader, r.sample_count).stride,
                    results=reader.results(r.ref), checks=reader.measurements(r.ref),
                    events=reader.events(r.ref)[-50:], certificates=reader.certificates(r.ref),
                    segments=_segments(web, reader, r),
                    address=request.path_params["uid"],
                    refresh=5 if checked is None else 30 if r.status == "running" else None)


def _report(web: Web, request: Request, *, full: bool) -> bytes:
    """The run's report: drawn from every k-th sample of a long run for the page, from
    all of them for the download (``full``); each kept per run state."""
    reader, filed = _run(web, request)
    r: Run = filed.item
    thinned = Thinned(reader, r.sample_count, segments=_segments(web, reader, r))
    drawn, stride = (reader, 1) if full or thinned.stride == 1 else (thinned, thinned.stride)
    key = (reader.store_uid(), r.id, r.status, r.sample_count, stride)

    def render() -> bytes:
        from reports.html_report import render_run_report

        return render_run_report(drawn, r).encode()
    return web.reports.get(key, render)


def _state(reader: Any, r: Run) -> tuple[Any, ...]:
    """What a run's kept page parts are kept under: they change only with these."""
    return (reader.store_uid(), r.id, r.status, r.sample_count, r.ended_at)


def _segments(web: Web, reader: Any, r: Run) -> list[str]:
    return web.segments(_state(reader, r), lambda: [s for s in reader.segments(r.ref) if s])


def report(web: Web, request: Request) -> Response:
    """The report for the run page's frame (headers: ``app.REPORT_CSP``)."""
    return Response(_report(web, request, full=False), media_type="text/html; charset=utf-8")


def report_download(web: Web, request: Request) -> Response:
    name = params.run_key(request.path_params["uid"])[1]
    return Response(_report(web, request, full=True), media_type="text/html; charset=utf-8",
                    headers={
        "Content-Disposition": f'attachment; filename="{name}.html"',
        "Content-Security-Policy": "default-src 'none'; style-src 'unsafe-inline'; "
                                   "img-src data:; sandbox"})


def certificates(web: Web, request: Request) -> Response:
    if request.query_params:
        raise BadInput("the certificates page takes no parameters")
    certs = sorted(web.source.certificates(), key=lambda c: c.item.issued_at, reverse=True)
    return web.page("certificates.html", certificates=[(c.station, c.item, _summary(c.item))
                                                       for c in certs])


def certificate(web: Web, request: Request) -> Response:
    number = params.certificate_number(request.path_params["number"])
    reader, filed = web.source.certificate(number)
    cert: StoredCertificate = filed.item
    run = reader.get_run(cert.run_id)
    return web.page("certificate.html", station=filed.station, cert=cert, run=run,
                    summary=_summary(cert), files=_files(cert),
                    checks=_checks(web, reader, cert), approve=_approve_command(cert))


def draft_file(web: Web, request: Request) -> Response:
    return certificate_file(web, request, draft=True)


def certificate_file(web: Web, request: Request, draft: bool = False) -> Response:
    """A certificate's file by its number and the file's name in the store (the signed
    one where there is one, ``draft/NAME`` for the draft's); never a path on disk."""
    number = params.certificate_number(request.path_params["number"])
    name = request.path_params["name"]
    _, filed = web.source.certificate(number)
    cert: StoredCertificate = filed.item
    stored = name if draft or APPROVED + name not in cert.files else APPROVED + name
    if stored not in cert.files:
        raise HTTPException(404, f"certificate {number} has no file {name}")
    data = web.source.certificate_file(number, stored)
    media = {".pdf": "application/pdf", ".xml": "application/xml", ".json": "application/json",
             ".csv": "text/csv; charset=utf-8"}.get(Path(name).suffix, "application/octet-stream")
    return Response(data, media_type=media, headers={
        "Content-Disposition": f'attachment; filename="{name}"',
        "Content-Security-Policy": "default-src 'none'; sandbox"})


def approvals(web: Web, request: Request) -> Response:
    if request.query_params:
        raise BadInput("the approval queue takes no parameters")
    drafts = sorted((c for c in web.source.certificates() if c.item.state == "draft"),
                    key=lambda c: c.item.issued_at)
    return web.page("approvals.html", drafts=[(c.station, c.item, _summary(c.item),
                                               _approve_command(c.item)) for c in drafts],
                    refresh=True)


def nightly(web: Web, request: Request) -> Response:
    from bench.app.web.nightly_page import nightly_context

    if request.query_params:
        raise BadInput("the nightly page takes no parameters")
    return web.page("nightly.html", **nightly_context(web, web.source.trends()))


def benches(web: Web, request: Request) -> Response:
    if request.query_params:
        raise BadInput("the benches page takes no parameters")
    return web.page("benches.html", benches=web.source.benches(), refresh=True)


# --- what a certificate's pages show ---------------------------------------------------
def _summary(cert: StoredCertificate) -> dict[str, Any]:
    """Customer, sub, verdicts and what an approver must look at, from its document."""
    doc = cert.document
    checks = (doc.get("as_left") or {}).get("checks") or []
    verdicts: dict[str, int] = {}
    for c in checks:
        verdicts[c.get("verdict", "?")] = verdicts.get(c.get("verdict", "?"), 0) + 1
    attention = [f"{c['station']} {c['quantity']}: {c['verdict']} (error {c['error']:g} "
                 f"{c.get('unit', '')}, limit {c['limit']:g})"
                 for c in checks if c.get("verdict") != "pass"]
    warnings = [*((doc.get("coefficients") or {}).get("notes") or ()),
                *([doc["recommendation"]] if doc.get("recommendation") else [])]
    approval = cert.action("approve")
    return {"customer": doc.get("customer", ""), "sub": (doc.get("item") or {}).get("serial"),
            "verdicts": verdicts, "attention": attention, "warnings": warnings,
            "conformity": doc.get("conformity", ""), "approver": approval.actor if approval
            else None, "approved_at": approval.t if approval else None,
            "replaces": cert.replaces}


def _files(cert: StoredCertificate) -> list[tuple[str, str, str]]:
    """(label, address, sha256) of each file: the signed ones, then the draft's."""
    base = f"/certificates/{cert.number}"
    signed = [(n[len(APPROVED):], f"{base}/{n[len(APPROVED):]}", h)
              for n, h in cert.files.items() if n.startswith(APPROVED)]
    draft = [(f"{n} (draft)" if signed else n, f"{base}/draft/{n}" if signed else f"{base}/{n}",
              h) for n, h in cert.files.items() if not n.startswith(APPROVED)]
    return signed + draft


def _checks(web: Web, reader: Any, cert: StoredCertificate) -> list[tuple[str, str]]:
    """``certificate verify``'s checks of the approved PDF in the store."""
    from bench.app.certificate_verify import verify_pdf

    name = f"{APPROVED}{cert.number}.pdf"
    if name not in cert.files:
        return [("missing", "not approved yet: there is no signed PDF to verify")]
    keys = web.source.keys
    if keys is None or not keys.has_ca:
        return [("missing", "no lab CA certificate in the keys folder (--keys): the "
                            "signature cannot be checked")]
    data = web.source.certificate_file(cert.number, name)
    return verify_pdf(data, Path(f"{cert.number}.pdf"), keys, reader).checks


def _approve_command(cert: StoredCertificate) -> str:
    return f"magbench certificate approve {cert.number} --approver NAME"


ROUTES: list[tuple[str, Callable[[Web, Request], Response]]] = [
    ("/", index), ("/runs", runs), ("/runs/{uid}", run), ("/runs/{uid}/report", report),
    ("/runs/{uid}/report.html", report_download), ("/certificates", certificates),
    ("/certificates/{number}", certificate), ("/certificates/{number}/{name}", certificate_file),
    ("/certificates/{number}/draft/{name}", draft_file),
    ("/approvals", approvals), ("/nightly", nightly), ("/benches", benches)]
