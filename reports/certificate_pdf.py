"""The calibration certificate as a PDF (ReportLab), with its DCC attached.

Every item ISO/IEC 17025 §7.8.2.1 and §7.8.4.1 asks for, in the order a reader looks for
them: who and what, the conformity statement, the results as found and as left with their
expanded uncertainties, the coefficients, conditions and traceability, the decision rule,
then the approval block, the runs' seals and the DCC's digest, and a clear end.  The
certificate number and "Page x of y" are on every page, and until it is approved every page
says DRAFT.  The font is DejaVu Sans from matplotlib's own files, so µ, °, ≤ and Δ print
on any machine that has magbench installed.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from decimal import Decimal
from pathlib import Path
from typing import Any

from pypdf import PdfReader, PdfWriter
from reportlab.lib import colors
from reportlab.lib.enums import TA_CENTER
from reportlab.lib.pagesizes import A4
from reportlab.lib.styles import ParagraphStyle
from reportlab.lib.units import mm
from reportlab.pdfbase import pdfmetrics
from reportlab.pdfbase.ttfonts import TTFont
from reportlab.pdfgen import canvas as rl_canvas
from reportlab.platypus import (
    KeepTogether,
    Paragraph,
    SimpleDocTemplate,
    Spacer,
    Table,
    TableStyle,
)

from bench.certification import model as cm
from bench.certification.uncertainty import format_uncertainty

FONT, BOLD = "MagbenchSans", "MagbenchSans-Bold"
MARGIN = 18 * mm
VERDICT_WORDS = {"pass": "conforms", "fail": "does not conform", "undecided": "undecided"}


def _register_fonts() -> None:
    if FONT in pdfmetrics.getRegisteredFontNames():
        return
    import matplotlib

    ttf = Path(matplotlib.get_data_path()) / "fonts" / "ttf"
    pdfmetrics.registerFont(TTFont(FONT, str(ttf / "DejaVuSans.ttf")))
    pdfmetrics.registerFont(TTFont(BOLD, str(ttf / "DejaVuSans-Bold.ttf")))
    pdfmetrics.registerFontFamily(FONT, normal=FONT, bold=BOLD, italic=FONT, boldItalic=BOLD)


def _styles() -> dict[str, ParagraphStyle]:
    base = ParagraphStyle("body", fontName=FONT, fontSize=9, leading=11.5)
    return {
        "body": base,
        "small": ParagraphStyle("small", parent=base, fontSize=7.5, leading=9.5),
        "title": ParagraphStyle("title", parent=base, fontName=BOLD, fontSize=17, leading=21,
                                alignment=TA_CENTER, spaceAfter=2 * mm),
        "h2": ParagraphStyle("h2", parent=base, fontName=BOLD, fontSize=11, leading=14,
                             spaceBefore=4 * mm, spaceAfter=1.5 * mm),
        "cell": ParagraphStyle("cell", parent=base, fontSize=8, leading=10),
        "statement": ParagraphStyle("statement", parent=base, fontName=BOLD, fontSize=10,
                                    leading=13, borderColor=colors.black, borderWidth=0.6,
                                    borderPadding=2.5 * mm, spaceBefore=3 * mm,
                                    spaceAfter=4 * mm),
    }


def _esc(text: Any) -> str:
    return (str(text).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;"))


def _fmt(value: float | None, digits: int = 3) -> str:
    return "—" if value is None or value != value else f"{value:.{digits}f}"


def u_decimals(U: float) -> int:
    """Decimal places of U as the certificate quotes it (``bench.certification.uncertainty``'s GUM
    rounding: two significant digits), so an error is shown to the same place."""
    return max(0, -int(Decimal(format_uncertainty(U)).as_tuple().exponent))


def _u_text(U: float | None) -> str:
    """U as quoted: two significant digits, trailing zero kept (0.40, not 0.4)."""
    if U is None or U != U or U <= 0:
        return "—"
    return format_uncertainty(U)


def _grid(rows: Sequence[Sequence[Any]], widths: Sequence[float], st: dict[str, Any],
          header_rows: int = 1, align_right: Sequence[int] = ()) -> Table:
    """A ruled table; header cells wrap (paragraphs), numeric columns align right."""
    cells = [[Paragraph(_esc(c), st["cell"]) if isinstance(c, str) and
              (r < header_rows or i not in align_right) else c
              for i, c in enumerate(row)] for r, row in enumerate(rows)]
    table = Table(cells, colWidths=widths, repeatRows=header_rows)
    style = [("GRID", (0, 0), (-1, -1), 0.4, colors.grey),
             ("FONT", (0, 0), (-1, -1), FONT, 8),
             ("VALIGN", (0, 0), (-1, -1), "TOP"),
             ("TOPPADDING", (0, 0), (-1, -1), 1.5), ("BOTTOMPADDING", (0, 0), (-1, -1), 1.5)]
    if header_rows:
        style += [("BACKGROUND", (0, 0), (-1, header_rows - 1), colors.HexColor("#e8e8e8"))]
    for col in align_right:
        style.append(("ALIGN", (col, header_rows), (col, -1), "RIGHT"))
    table.setStyle(TableStyle(style))
    return table


def _key_values(pairs: Sequence[tuple[str, str]], st: dict[str, Any], width: float) -> Table:
    rows = [[Paragraph(f"<b>{_esc(k)}</b>", st["cell"]), Paragraph(_esc(v), st["cell"])]
            for k, v in pairs]
    table = Table(rows, colWidths=[0.28 * width, 0.72 * width])
    table.setStyle(TableStyle([("VALIGN", (0, 0), (-1, -1), "TOP"),
                               ("TOPPADDING", (0, 0), (-1, -1), 1),
                               ("BOTTOMPADDING", (0, 0), (-1, -1), 1),
                               ("LINEBELOW", (0, 0), (-1, -1), 0.25, colors.lightgrey)]))
    return table


VERDICT_MARKS = {"pass": "✓", "fail": "✗", "undecided": "?"}
MARK_LEGEND = "✓ conforms, ✗ does not conform, ? undecided (no statement possible)"


def _results_table(results: cm.Results, st: dict[str, Any], width: float,
                   with_u: bool) -> Table:
    """One row per station; per quantity its error, U (as left) and the verdict mark;
    the limits in the header."""
    stations: dict[str, dict[str, cm.Check]] = {}
    for c in results.checks:
        stations.setdefault(c.station, {})[c.quantity] = c
    quantities = [q for q in cm.QUANTITIES if any(q in row for row in stations.values())]
    limits = {q: next(row[q].limit for row in stations.values() if q in row)
              for q in quantities}
    per_q = [0.62, 0.5, 0.22] if with_u else [0.9, 0.22]
    n = len(per_q)
    top: list[Any] = ["station"]
    sub: list[Any] = [""]
    for q in quantities:
        top += [f"{q} ({cm.UNITS[q]}), limit ±{limits[q]:g}"] + [""] * (n - 1)
        sub += ["error", *(["U"] if with_u else []), ""]
    rows: list[list[Any]] = [top, sub]
    for station, row in stations.items():
        cells: list[Any] = [station]
        for q in quantities:
            c = row.get(q)
            if c is None:
                cells += ["—"] * (n - 1) + [""]
                continue
            # the error to the decimal place of its U (GUM 7.2.6); without U, 1 nT / 0.001°
            digits = u_decimals(c.U) if c.U else 0 if c.unit == "nT" else 3
            cells += [_fmt(c.error, digits), *([_u_text(c.U)] if with_u else []),
                      VERDICT_MARKS.get(c.verdict, c.verdict)]
        rows.append(cells)
    fractions = [1.0] + per_q * len(quantities)
    widths = [f / sum(fractions) * width for f in fractions]
    numeric = list(range(1, len(top)))
    table = _grid(rows, widths, st, align_right=numeric, header_rows=2)
    table.setStyle(TableStyle(
        [("SPAN", (0, 0), (0, 1))]
        + [("SPAN", (1 + i * n, 0), (n * (i + 1), 0)) for i in range(len(quantities))]))
    return table


def _integrity(integrity: cm.Integrity, st: dict[str, Any], width: float) -> list[Any]:
    rows = [["Run", "Role", "Records", "Seal"]]
    for r in integrity.runs:
        seal = (f"sealed by {r.signer}; head {r.head}" if r.head else r.state)
        rows.append([r.run, r.role, str(r.records), Paragraph(_esc(seal), st["cell"])])
    return [
        Paragraph("Records and integrity", st["h2"]),
        Paragraph("Each run's records are chained by SHA-256 digests as they are stored, and "
                  "the bench that made the run signed the last digest (its seal). "
                  "<i>magbench certificate verify</i> checks the signature of this file "
                  "against the laboratory's CA, the attached DCC against the digest below, "
                  "and each run's records against its seal.", st["body"]),
        Spacer(1, 2 * mm),
        _grid(rows, [0.2 * width, 0.2 * width, 0.1 * width, 0.5 * width], st,
              align_right=[2]),
        Spacer(1, 1.5 * mm),
        Paragraph(f"Attached DCC {_esc(integrity.dcc_name)}: SHA-256 "
                  f"{integrity.dcc_sha256}", st["small"]),
    ]


def _story(cert: cm.Certificate, width: float,
           integrity: cm.Integrity | None = None) -> list[Any]:
    st = _styles()
    lab, item, cond = cert.laboratory, cert.item, cert.conditions
    story: list[Any] = [
        Paragraph("Calibration Certificate", st["title"]),
        Paragraph(f"<b>{_esc(lab.name)}</b><br/>{_esc(lab.address)}"
                  + (f"<br/>Accreditation: {_esc(lab.accreditation_id)}"
                     if lab.accreditation_id else "<br/>Not an accredited calibration"),
                  ParagraphStyle("lab", parent=st["body"], alignment=TA_CENTER)),
        Spacer(1, 4 * mm),
        _key_values([
            ("Certificate number", cert.number),
            ("Customer", cert.customer),
            ("Item", f"{item.description}; model {item.model}, serial {item.serial}, "
                     f"firmware {item.firmware}"),
            ("Condition on receipt", item.condition),
            ("Date of receipt", cert.received),
            ("Date of calibration", cert.calibrated),
            ("Date of issue", cert.issued),
            ("Place of calibration", lab.site),
            ("Method", f"{cert.procedure} (magbench {cert.software_version}); no deviation "
                       "from the method"),
            ("Runs", f"calibration {cert.calibration_run}; as-left verification "
                     f"{cert.as_left.run}"
                     + (f"; as-found verification {cert.as_found.run}"
                        if cert.as_found else "")),
            ("Operator", cert.operator),
        ], st, width),
        Paragraph(_esc(cert.conformity), st["statement"]),
    ]
    if cert.replaces:
        story.insert(-1, Paragraph(f"<b>This certificate replaces certificate "
                                   f"{_esc(cert.replaces)}</b>, which is no longer valid. "
                                   f"Reason for the amendment: {_esc(cert.amendment or '')}",
                                   st["body"]))
    if cert.recommendation:
        story.append(Paragraph(f"<b>Recommendation:</b> {_esc(cert.recommendation)}",
                               st["body"]))
    max_u = ", ".join(f"{q} {_u_text(cert.max_U.get(q))} {cm.UNITS[q]}"
                      for q in cm.QUANTITIES)
    story += [
        Paragraph("Results as left (after adjustment)", st["h2"]),
        *([Paragraph(_esc(cert.tool.statement), st["body"])] if cert.tool else []),
        Paragraph(f"Calibration {cert.as_left.calibration_applied} applied"
                  + (" by the instrument itself" if cert.tool else "") + ". The expanded "
                  f"uncertainty U is the combined standard uncertainty multiplied by the "
                  f"coverage factor k = {cm.COVERAGE_FACTOR:g}, which for a normal "
                  f"distribution corresponds to a coverage probability of about "
                  f"{100 * cm.COVERAGE_PROBABILITY:.0f} %. Largest U over the stations: "
                  f"{max_u}.", st["body"]),
        Spacer(1, 2 * mm),
        _results_table(cert.as_left, st, width, with_u=True),
        Paragraph(MARK_LEGEND, st["small"]),
    ]
    if cert.as_found is not None:
        story += [
            Paragraph("Results as found (before adjustment)", st["h2"]),
            Paragraph(f"Calibration applied: {_esc(cert.as_found.calibration_applied)}. "
                      "Values against the limits, for information; no uncertainty "
                      "evaluated.", st["body"]),
            Spacer(1, 2 * mm),
            _results_table(cert.as_found, st, width, with_u=False),
            Paragraph(MARK_LEGEND, st["small"]),
        ]
    co = cert.coefficients
    k_rows = [["", "column 1", "column 2", "column 3", "b (µT)"]]
    for i, row in enumerate(co.K):
        k_rows.append([f"K row {i + 1}", *(f"{v:.6f}" for v in row), f"{co.b[i]:.4f}"])
    thermal = ("no temperature model (off)" if co.thermal_model == "off" else
               f"linear about {co.t_ref_c:.2f} °C: db/dT = "
               + ", ".join(f"{v:.5f}" for v in co.db_dT_uT_per_c or ()) + " µT/°C")
    story += [
        KeepTogether([
            Paragraph("Coefficients", st["h2"]),
            Paragraph(f"Model B = K (m − b), {co.model} model ({len(co.K) * 3 + 3} "
                      f"parameters), method {co.method}, {co.handedness}-handed; fit "
                      f"residual {co.field_error_rms_uT:.4f} µT rms; {thermal}. The same "
                      f"values, with the certificate number, are in the coefficient files "
                      f"for the tool's firmware.", st["body"]),
            Spacer(1, 2 * mm),
            _grid(k_rows, [0.2 * width] + [0.2 * width] * 4, st, align_right=[1, 2, 3, 4]),
        ]),
        Paragraph("Conditions", st["h2"]),
        _key_values([
            ("Temperature of the sub", "not recorded" if cond.temperature_range_c is None
             else f"{cond.temperature_range_c[0]:.1f} to {cond.temperature_range_c[1]:.1f} "
                  "°C during the calibration"),
            ("Reference field", f"total {cond.reference_total_uT:.3f} µT, dip "
                                f"{cond.reference_dip_deg:.3f}°, declination "
                                f"{cond.reference_declination_deg:.3f}°"),
            ("Its source", cond.reference_source),
            ("Its standard uncertainty", f"total {cond.reference_u_total_nT:.0f} nT, dip "
                                         f"{cond.reference_u_dip_deg:.2f}°, declination "
                                         f"{cond.reference_u_declination_deg:.2f}° (k = 1)"),
        ], st, width),
        Paragraph("Metrological traceability", st["h2"]),
        _key_values([
            ("Angles", f"{cert.traceability.encoders} (standard uncertainty "
                       f"{cert.traceability.encoder_u_deg:g}°)"),
            ("Field reference", cert.traceability.reference),
        ], st, width),
        Paragraph("Decision rule", st["h2"]),
        Paragraph(_esc(cert.decision_rule.statement), st["body"]),
        KeepTogether([
            Paragraph("Approval", st["h2"]),
            _key_values([
                ("Authorised by", cert.approval.name or "pending approval"),
                ("Role", cert.approval.role or "—"),
                ("Date", cert.approval.approved_at or "—"),
                ("Signature", "electronic signature of this file (PAdES), issued by the "
                              "laboratory's CA" if cert.approval.name
                 else "not yet approved: this certificate is not valid until approved"),
            ], st, width),
        ]),
        *(_integrity(integrity, st, width) if integrity else []),
        Spacer(1, 5 * mm),
        Paragraph("The results relate only to the item calibrated. This certificate shall "
                  "not be reproduced except in full without the written approval of the "
                  "laboratory. The machine-readable Digital Calibration Certificate (DCC "
                  "3.1.2) with the same content is attached to this file.", st["small"]),
        Spacer(1, 3 * mm),
        Paragraph("— End of certificate —", ParagraphStyle("end", parent=st["body"],
                                                           alignment=TA_CENTER,
                                                           fontName=BOLD)),
    ]
    return story


class _NumberedCanvas(rl_canvas.Canvas):
    """Two passes: the page total is known only at the end ("Page x of y")."""

    number = ""
    draft = False

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._pages: list[dict[str, Any]] = []

    def showPage(self) -> None:  # noqa: N802 (ReportLab's name)
        self._pages.append(dict(self.__dict__))
        self._startPage()

    def save(self) -> None:
        total = len(self._pages)
        for state in self._pages:
            self.__dict__.update(state)
            self._footer(total)
            super().showPage()
        super().save()

    def _footer(self, total: int) -> None:
        width, height = A4
        self.setFont(FONT, 8)
        self.drawString(MARGIN, height - 11 * mm, f"Certificate {self.number}")
        self.drawRightString(width - MARGIN, height - 11 * mm,
                             f"Page {self._pageNumber} of {total}")
        self.drawCentredString(width / 2, 10 * mm,
                               f"Certificate {self.number} — page {self._pageNumber} of "
                               f"{total} — not to be reproduced except in full")
        if self.draft:
            self._draft_mark(width, height)

    def _draft_mark(self, width: float, height: float) -> None:
        """DRAFT across the page and in the header: a draft must not pass for a
        certificate, even printed one page at a time."""
        self.saveState()
        self.setFillColor(colors.red)
        self.setFont(BOLD, 9)
        self.drawCentredString(width / 2, height - 11 * mm, "DRAFT — NOT APPROVED, NOT VALID")
        self.setFillColor(colors.Color(1, 0, 0, alpha=0.12))
        self.setFont(BOLD, 110)
        self.translate(width / 2, height / 2)
        self.rotate(45)
        self.drawCentredString(0, -35, "DRAFT")
        self.restoreState()


def certificate_pdf(cert: cm.Certificate, attachments: dict[str, bytes] | None = None,
                    integrity: cm.Integrity | None = None) -> bytes:
    """The PDF bytes, with ``attachments`` (file name → bytes: the DCC, the integrity
    record) embedded; ``integrity`` is also printed."""
    _register_fonts()
    buffer = io.BytesIO()
    doc = SimpleDocTemplate(buffer, pagesize=A4, leftMargin=MARGIN, rightMargin=MARGIN,
                            topMargin=16 * mm, bottomMargin=16 * mm,
                            title=f"Calibration Certificate {cert.number}",
                            author=cert.laboratory.name,
                            subject=f"{cert.item.model} serial {cert.item.serial}",
                            creator=f"magbench {cert.software_version}", invariant=1)
    canvas_class = type("CertificateCanvas", (_NumberedCanvas,),
                        {"number": cert.number, "draft": cert.draft})
    doc.build(_story(cert, A4[0] - 2 * MARGIN, integrity), canvasmaker=canvas_class)
    if not attachments:
        return buffer.getvalue()
    writer = PdfWriter(clone_from=PdfReader(io.BytesIO(buffer.getvalue())))
    for name, data in attachments.items():
        writer.add_attachment(name, data)
    out = io.BytesIO()
    writer.write(out)
    return out.getvalue()
