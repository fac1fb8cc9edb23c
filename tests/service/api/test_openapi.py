"""The committed OpenAPI document matches the app, and declares what the app can answer."""

from __future__ import annotations

import json
from pathlib import Path

from service.commands.server import openapi_document, openapi_text
from service.settings import Settings

SPEC = Path(__file__).resolve().parents[3] / "openapi" / "openapi.json"
"""The committed document."""


def test_committed_document_matches_the_app() -> None:
    assert SPEC.read_text(encoding="utf-8") == openapi_text(), (
        "openapi/openapi.json drifted from the app; regenerate it with "
        "`fleet openapi -o openapi/openapi.json`"
    )


def test_fleet_openapi_writes_and_checks(tmp_path: Path) -> None:
    from service.cli import main

    out = tmp_path / "spec.json"
    assert main(["openapi", "-o", str(out), "--check"]) == 1
    assert main(["openapi", "-o", str(out)]) == 0
    assert json.loads(out.read_text()) == openapi_document()
    assert main(["openapi", "-o", str(out), "--check"]) == 0
    out.write_text(out.read_text().replace("Continuum", "Contnuum"))
    assert main(["openapi", "-o", str(out), "--check"]) == 1


def test_error_responses_are_declared() -> None:
    doc = openapi_document()
    ops = {
        (method.upper(), path): op
        for path, item in doc["paths"].items()
        for method, op in item.items()
    }
    server = {"408", "503"}  # any request: read deadlines, connection/request limits, store
    writes = server | {"507"}  # and a write: the disk full
    expected = {
        ("POST", "/missions"): {"201", "401", "413", "422"} | writes,
        ("GET", "/missions"): {"200", "401", "422"} | server,
        ("GET", "/missions/{mission_id}"): {"200", "401", "404", "422"} | server,
        ("DELETE", "/missions/{mission_id}"): {"204", "401", "404", "409", "422"} | writes,
        ("GET", "/missions/{mission_id}/plan"): {"200", "401", "404", "422"} | server,
        ("GET", "/missions/{mission_id}/certificate"): {"200", "401", "404", "422"} | server,
        ("GET", "/missions/{mission_id}/samples"): {"200", "401", "404", "422"} | server,
        ("GET", "/missions/{mission_id}/report"): {"200", "401", "404", "422"} | server,
        ("POST", "/missions/{mission_id}/start"): {"200", "401", "404", "409", "413", "422"}
        | writes,
        ("POST", "/missions/{mission_id}/pause"): {"200", "401", "404", "409", "422"} | writes,
        ("POST", "/missions/{mission_id}/resume"): {"200", "401", "404", "409", "413", "422"}
        | writes,
        ("POST", "/missions/{mission_id}/abort"): {"200", "401", "404", "409", "422"} | writes,
        ("POST", "/missions/{mission_id}/obstacles"): {"200", "401", "404", "409", "413", "422"}
        | writes,
        ("GET", "/missions/{mission_id}/timeline"): {"200", "401", "404", "422"} | server,
        ("GET", "/missions/{mission_id}/plans/{index}"): {"200", "401", "404", "422"} | server,
        ("GET", "/healthz"): {"200"} | server,
        ("GET", "/version"): {"200"} | server,
    }
    assert set(ops) == set(expected)
    for key, codes in expected.items():
        assert set(ops[key]["responses"]) == codes, key
        for code in codes - {"200", "201", "204"}:
            ref = ops[key]["responses"][code]["content"]["application/json"]["schema"]["$ref"]
            # a refused start or resume also carries the earliest or latest time (422) or the
            # agents not ready (409); a refused delete when it may be deleted (409)
            refused = key[1].endswith(("/start", "/resume")) and code in ("409", "422")
            model = "StartRefusedOut" if refused else "ErrorOut"
            if key == ("DELETE", "/missions/{mission_id}") and code == "409":
                model = "DeleteRefusedOut"
            assert ref == f"#/components/schemas/{model}", (key, code)
        assert "Retry-After" in ops[key]["responses"]["503"]["headers"], key
    delete_409 = ops[("DELETE", "/missions/{mission_id}")]["responses"]["409"]
    assert "Retry-After" in delete_409["headers"]
    samples_503 = ops[("GET", "/missions/{mission_id}/samples")]["responses"]["503"]
    assert "max_sample_requests" in samples_503["description"]
    refused = doc["components"]["schemas"]["StartRefusedOut"]["properties"]
    assert {"earliest_start_unix_s", "latest_start_unix_s"} <= set(refused)
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    body = ops[("POST", "/missions")]["requestBody"]["content"]["application/json"]["schema"]
    assert body == {"$ref": "#/components/schemas/Scenario"}
    assert doc["components"]["schemas"]["Scenario"]["additionalProperties"] is False
    writes = {k for k in ops if k[0] in ("POST", "DELETE")}
    for key in writes:
        assert ops[key]["security"] == [{"HTTPBearer": []}], key


def test_serve_help_documents_every_setting(capsys) -> None:
    from service.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    help_text = sub.choices["serve"].format_help()
    for name in Settings.model_fields:
        assert "--" + name.replace("_", "-") in help_text, name
        assert f"FLEET_{name.upper()}" in help_text.replace("\n", "").replace(" ", ""), name


def test_flags_override_environment(monkeypatch, tmp_path: Path) -> None:
    from service.cli import build_parser
    from service.commands.server import settings_from_args

    monkeypatch.setenv("FLEET_PORT", "9100")
    monkeypatch.setenv("FLEET_HOST", "127.0.0.2")
    args = build_parser().parse_args(
        ["serve", "--port", "9200", "--data-dir", str(tmp_path), "--no-open-reads"]
    )
    s = settings_from_args(args)
    assert (s.port, s.host, s.data_dir, s.open_reads) == (9200, "127.0.0.2", tmp_path, False)
