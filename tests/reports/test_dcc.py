"""The DCC (PTB DCC 3.1.2 XML): it validates against the vendored schemas, it says what the
certificate says (read back from the XML), a broken one is rejected naming its path, and the
vendored schemas are the shared ones, byte for byte."""

from __future__ import annotations

import dataclasses
import time
import xml.etree.ElementTree as ET
from importlib import resources
from pathlib import Path

import pytest
from helpers.certificates import make_certificate

from bench.certification.model import (
    Approval,
    Certificate,
    Results,
)
from reports.dcc import DCCInvalid, dcc_schema, dcc_xml, validate_dcc

SHARED = Path("/work/shared/standards/dcc")
VENDORED = ("dcc-3.1.2.xsd", "SI_Format-2.1.0.xsd", "COPYING.LESSER")
NS = {"dcc": "https://ptb.de/dcc", "si": "https://ptb.de/si"}
@pytest.fixture(scope="module")
def cert() -> Certificate:
    return make_certificate()


@pytest.fixture(scope="module")
def xml(cert: Certificate) -> bytes:
    return dcc_xml(cert)


def _text(element: ET.Element, path: str) -> str:
    found = element.find(path, NS)
    assert found is not None, path
    return found.text or ""


def _person(root: ET.Element, ref: str) -> ET.Element:
    """The dcc:respPerson whose dcc:person has the refType."""
    [found] = [p for p in root.iterfind(".//dcc:respPerson", NS)
               if _ref(p, "person", ref)]
    return found


def _ref(root: ET.Element, tag: str, ref: str) -> list[ET.Element]:
    return [e for e in root.iter(f"{{{NS['dcc']}}}{tag}")
            if ref in (e.get("refType") or "").split()]


def test_the_dcc_validates_and_is_a_3_1_2_document(xml: bytes) -> None:
    validate_dcc(xml)  # and dcc_xml validated it before returning
    root = ET.fromstring(xml)
    assert root.tag == "{https://ptb.de/dcc}digitalCalibrationCertificate"
    assert root.get("schemaVersion") == "3.1.2"
    assert xml.startswith(b"<?xml version='1.0' encoding='utf-8'?>")


def test_administrative_data_read_back(cert: Certificate, xml: bytes) -> None:
    admin = ET.fromstring(xml).find("dcc:administrativeData", NS)
    assert admin is not None
    core = admin.find("dcc:coreData", NS)
    assert core is not None
    assert _text(core, "dcc:uniqueIdentifier") == cert.number
    assert _text(core, "dcc:receiptDate") == cert.received
    assert _text(core, "dcc:beginPerformanceDate") == cert.calibrated
    assert _text(core, "dcc:endPerformanceDate") == cert.calibrated
    assert _text(core, "dcc:usedLangCodeISO639_1") == "en"
    [issued] = _ref(admin, "statement", "magbench_issueDate")
    assert _text(issued, "dcc:date") == cert.issued
    software = admin.find("dcc:dccSoftware/dcc:software", NS)
    assert software is not None
    assert _text(software, "dcc:name/dcc:content") == "magbench"
    assert _text(software, "dcc:release") == cert.software_version

    item = admin.find("dcc:items/dcc:item", NS)
    assert item is not None
    assert _text(item, "dcc:model") == cert.item.model
    [serial] = _ref(item, "identification", "magbench_serial")
    assert _text(serial, "dcc:value") == cert.item.serial
    [firmware] = _ref(item, "identification", "magbench_firmware")
    assert _text(firmware, "dcc:value") == cert.item.firmware

    lab = admin.find("dcc:calibrationLaboratory", NS)
    assert lab is not None
    assert _text(lab, "dcc:calibrationLaboratoryCode") == cert.laboratory.accreditation_id
    assert _text(lab, "dcc:contact/dcc:name/dcc:content") == cert.laboratory.name
    assert _text(lab, "dcc:contact/dcc:location/dcc:further/dcc:content") \
        == cert.laboratory.address
    assert _text(admin, "dcc:customer/dcc:name/dcc:content") == cert.customer

    [rule] = _ref(admin, "statement", "magbench_decisionRule")
    assert _text(rule, "dcc:declaration/dcc:content") == cert.decision_rule.statement
    [conformity] = _ref(admin, "statement", "magbench_conformity")
    assert _text(conformity, "dcc:declaration/dcc:content") == cert.conformity
    assert _text(conformity, "dcc:conformity") == "fail"


def test_an_unapproved_certificate_says_pending_and_an_approved_one_names_the_signer() -> None:
    pending = ET.fromstring(dcc_xml(make_certificate()))
    person = _person(pending, "magbench_approval")
    assert _text(person, "dcc:person/dcc:name/dcc:content") == "pending approval"
    assert person.find("dcc:mainSigner", NS) is None

    approved = ET.fromstring(dcc_xml(make_certificate(
        approval=Approval("B. Signer", "head of laboratory", "2026-12-18T10:00:00Z"))))
    person = _person(approved, "magbench_approval")
    assert _text(person, "dcc:person/dcc:name/dcc:content") == "B. Signer"
    assert _text(person, "dcc:role") == "head of laboratory"
    assert _text(person, "dcc:mainSigner") == "true"
    assert "2026-12-18T10:00:00Z" in _text(person, "dcc:description/dcc:content")


def _read_checks(result: ET.Element) -> list[tuple[str, str, float, str, float, float | None,
                                                    str]]:
    """(station, quantity, error, unit, limit, U, verdict) as the XML states them."""
    checks = []
    for station in _ref(result, "result", "magbench_station"):
        name = _text(station, "dcc:name/dcc:content")
        for quantity in _ref(station, "quantity", "magbench_check"):
            real = quantity.find("si:real", NS)
            assert real is not None
            U = real.find("si:expandedUnc", NS)
            if U is not None:
                assert _text(U, "si:coverageFactor") == "2"
                assert _text(U, "si:coverageProbability") == "0.95"
            [verdict] = _ref(quantity, "metaData", "magbench_verdict")
            conformity = verdict.find("dcc:conformity", NS)
            stated = _text(verdict, "dcc:declaration/dcc:content").split(":")[0]
            if conformity is not None:
                assert conformity.text == stated
            else:
                assert stated == "undecided"
            [limit] = _ref(verdict, "quantity", "magbench_limit")
            checks.append((name, _text(real, "si:label"), float(_text(real, "si:value")),
                           _text(real, "si:unit"), float(_text(limit, "si:real/si:value")),
                           None if U is None else float(_text(U, "si:uncertainty")), stated))
    return checks


def _expected(results: Results) -> list[tuple]:
    unit = {"nT": r"\nano\tesla", "deg": r"\degree"}
    return [(c.station, c.quantity, c.error, unit[c.unit], c.limit, c.U, c.verdict)
            for c in results.checks]


def test_checks_read_back_with_U_and_verdicts(cert: Certificate, xml: bytes) -> None:
    root = ET.fromstring(xml)
    [as_left] = _ref(root, "measurementResult", "magbench_asLeft")
    [as_found] = _ref(root, "measurementResult", "magbench_asFound")
    assert cert.as_found is not None
    left = _read_checks(as_left)
    assert left == _expected(cert.as_left)
    assert len(left) == 48 and {v for *_, v in left} == {"pass", "fail", "undecided"}
    found = _read_checks(as_found)
    assert found == _expected(cert.as_found)
    assert all(U is None for *_, U, _v in found)
    verdict = as_left.find("dcc:measurementMetaData/dcc:metaData", NS)
    assert verdict is not None and verdict.get("refType") == "magbench_verdict"
    assert _text(verdict, "dcc:conformity") == "fail"
    [status] = {e.text for e in as_left.iter(f"{{{NS['dcc']}}}status")}
    assert status == "afterAdjustment"
    [max_U] = _ref(as_left, "result", "magbench_maxU")
    stated = {_text(q, "si:real/si:label"): float(_text(q, "si:real/si:value"))
              for q in max_U.iterfind("dcc:data/dcc:quantity", NS)}
    assert stated == cert.max_U


def test_coefficients_and_conditions_read_back(cert: Certificate, xml: bytes) -> None:
    root = ET.fromstring(xml)
    [adjustment] = _ref(root, "measurementResult", "magbench_adjustment")
    [k] = _ref(adjustment, "quantity", "magbench_K")
    assert [float(v) for v in _text(k, "si:realListXMLList/si:valueXMLList").split()] \
        == [x for row in cert.coefficients.K for x in row]
    assert set(_text(k, "si:realListXMLList/si:unitXMLList").split()) == {r"\one"}
    assert _text(k, "si:realListXMLList/si:labelXMLList").split()[5] == "K23"
    [b] = _ref(adjustment, "quantity", "magbench_b")
    assert [float(v) for v in _text(b, "si:realListXMLList/si:valueXMLList").split()] \
        == list(cert.coefficients.b)
    assert set(_text(b, "si:realListXMLList/si:unitXMLList").split()) == {r"\micro\tesla"}
    [model] = _ref(adjustment, "usedMethod", "magbench_calibrationModel")
    assert _text(model, "dcc:name/dcc:content") == "calibration model: full"
    assert "fit method: auto" in _text(model, "dcc:description/dcc:content")
    [handedness] = _ref(adjustment, "result", "magbench_handedness")
    assert _text(handedness, "dcc:data/dcc:text/dcc:content") == "right"
    [t_ref] = _ref(adjustment, "quantity", "magbench_tRef")
    assert float(_text(t_ref, "si:real/si:value")) == cert.coefficients.t_ref_c
    [t_min] = _ref(adjustment, "quantity", "magbench_temperatureMin")
    assert float(_text(t_min, "si:real/si:value")) == 19.5
    [total] = _ref(adjustment, "quantity", "magbench_referenceTotal")
    assert float(_text(total, "si:real/si:value")) == cert.conditions.reference_total_uT
    assert float(_text(total, "si:real/si:expandedUnc/si:uncertainty")) \
        == pytest.approx(2 * cert.conditions.reference_u_total_nT / 1000)


def test_no_as_found_and_no_thermal_model_still_validate() -> None:
    root = ET.fromstring(dcc_xml(make_certificate(thermal=False, as_found=False)))
    assert not _ref(root, "measurementResult", "magbench_asFound")
    [thermal] = _ref(root, "result", "magbench_thermal")
    assert _text(thermal, "dcc:data/dcc:text/dcc:content") == "no thermal model fitted"


def _remove(xml: bytes, path: str) -> bytes:
    root = ET.fromstring(xml)
    parent_path, _, child = path.rpartition("/")
    parent = root.find(parent_path, NS)
    assert parent is not None
    found = parent.find(child, NS)
    assert found is not None
    parent.remove(found)
    return ET.tostring(root, encoding="utf-8")


def test_a_dcc_missing_a_required_element_is_rejected_naming_the_path(xml: bytes) -> None:
    broken = _remove(xml, "dcc:administrativeData/dcc:coreData/dcc:uniqueIdentifier")
    with pytest.raises(DCCInvalid, match=r"coreData"):
        validate_dcc(broken)


def test_a_value_or_unit_of_the_wrong_type_is_rejected(xml: bytes) -> None:
    with pytest.raises(DCCInvalid, match=r"expandedUnc|coverageFactor"):
        validate_dcc(xml.replace(b"<si:coverageFactor>2<", b"<si:coverageFactor>0<", 1))
    with pytest.raises(DCCInvalid, match=r"value"):
        validate_dcc(xml.replace(b"<si:value>", b"<si:value>NaN", 1))
    root = ET.fromstring(xml)
    unit = root.find(".//si:real/si:unit", NS)
    assert unit is not None
    ET.SubElement(unit, "{https://ptb.de/si}tesla")  # a unit is a string, not markup
    with pytest.raises(DCCInvalid, match=r"unit"):
        validate_dcc(ET.tostring(root, encoding="utf-8"))
    with pytest.raises(DCCInvalid, match="well-formed"):
        validate_dcc(xml[:-40])


def test_values_d_si_cannot_carry_are_refused_before_writing(cert: Certificate) -> None:
    bad = dataclasses.replace(cert, coefficients=dataclasses.replace(
        cert.coefficients, b=(float("nan"), 0.0, 0.0)))
    with pytest.raises(ValueError, match="finite"):
        dcc_xml(bad)
    bad = dataclasses.replace(cert, issued="18/12/2026")
    with pytest.raises(DCCInvalid, match="date"):
        dcc_xml(bad)


def test_the_vendored_schemas_are_package_data() -> None:
    folder = resources.files("reports").joinpath("schemas", "dcc")
    for name in (*VENDORED, "README.md"):
        assert folder.joinpath(name).is_file(), name


@pytest.mark.skipif(not SHARED.is_dir(), reason=f"{SHARED} absent (CI clones only the repo)")
def test_the_vendored_schemas_are_the_shared_ones_unmodified() -> None:
    folder = resources.files("reports").joinpath("schemas", "dcc")
    for name in VENDORED:
        assert folder.joinpath(name).read_bytes() == (SHARED / name).read_bytes(), name


def test_the_schema_is_loaded_once(xml: bytes) -> None:
    assert dcc_schema() is dcc_schema()
    start = time.perf_counter()
    validate_dcc(xml)
    assert time.perf_counter() - start < 5.0  # no reload, no network
