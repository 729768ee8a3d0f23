"""Bad input against the REST API as the daemon serves it: schemathesis generates
requests (valid and invalid) from the app's own OpenAPI and sends them with the token
to a real `uscald serve` on the embedded emulated cell. No answer is a 5xx, and every
answer conforms to the schema (documented status, content type and body). Without a
token, every protected route answers 401 with a JSON message."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from service_daemon import API, AUTH, SHORT_RUN, Daemon, running_daemon

# ~10 operations x up to this many examples each: a few hundred requests, < 60 s here
EXAMPLES = 60
OPEN = {f"{API}/health"}


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Daemon]:
    # runs as short as the procedure allows: a generated trigger starts a real one
    with running_daemon(tmp_path_factory.mktemp("schemathesis"), fine_poses=SHORT_RUN) as d:
        yield d


@pytest.fixture(scope="module")
def api_schema(daemon: Daemon) -> schemathesis.BaseSchema:
    schema = schemathesis.openapi.from_url(daemon.base + "/openapi.json")
    # the API only: the status page and /docs are HTML for people
    return schema.include(path_regex=f"^{API}/")


CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance,
          response_schema_conformance]


def _fuzz(op: schemathesis.APIOperation, cases: st.SearchStrategy[schemathesis.Case],
          statuses: list[tuple[str, int]]) -> None:
    @given(case=cases)
    @settings(max_examples=EXAMPLES, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    def run(case: schemathesis.Case) -> None:
        r = case.call_and_validate(headers=AUTH, timeout=30, checks=CHECKS)
        statuses.append((op.label, r.status_code))

    run()


def test_generated_requests_no_5xx_and_conforming_answers(
        daemon: Daemon, api_schema: schemathesis.BaseSchema) -> None:
    # a finished run, so that the run routes also see an id that exists (most
    # generated ids do not); the generated triggers start more
    with httpx.Client(base_url=daemon.base + API, headers=AUTH, timeout=60.0) as c:
        run_id = c.post("/calibrations", json={}).json()["id"]
        with c.stream("GET", f"/calibrations/{run_id}/events") as r:
            for _ in r.iter_lines():
                pass
        assert c.get(f"/calibrations/{run_id}").json()["state"] == "succeeded"
    # each operation on its own, valid and invalid requests (schemathesis' pytest plugin
    # is not used: it does not run on this pytest)
    failures: list[str] = []
    statuses: list[tuple[str, int]] = []
    for result in api_schema.get_all_operations():
        op = result.ok()
        modes = [op.as_strategy(GenerationMode.POSITIVE),
                 op.as_strategy(GenerationMode.NEGATIVE)]
        if "{run_id}" in op.path:
            modes.append(op.as_strategy(GenerationMode.POSITIVE,
                                        path_parameters={"run_id": run_id}))
        try:
            _fuzz(op, st.one_of(modes), statuses)
        except Exception as exc:  # every operation's failure, together
            failures.append(f"{op.label}: {type(exc).__name__}: {exc}")
    tried = {label for label, _ in statuses}
    print(f"{len(statuses)} requests:", sorted(Counter(statuses).items()))
    assert len(tried) >= 10, tried
    assert not failures, "\n\n".join(failures)
    # the generated requests reached past validation too: some were accepted
    assert {code for _, code in statuses} & {200, 202}
    assert any(label.endswith("{run_id}") and code == 200 for label, code in statuses)


def _fill(path: str) -> str:
    return path.replace("{run_id}", "nope").replace("{version}", "0")


def test_every_protected_route_is_401_without_a_token(daemon: Daemon) -> None:
    spec = httpx.get(daemon.base + "/openapi.json").json()
    routes = [(m.upper(), p) for p, ops in spec["paths"].items() if p.startswith(API)
              for m in ops]
    protected = [(m, p) for m, p in routes if p not in OPEN]
    # every route of the API at the time of writing (more may come: they are covered)
    assert {("POST", f"{API}/calibrations"), ("GET", f"{API}/calibrations"),
            ("GET", f"{API}/calibrations/{{run_id}}"),
            ("GET", f"{API}/calibrations/{{run_id}}/events"),
            ("GET", f"{API}/calibrations/{{run_id}}/observations"),
            ("POST", f"{API}/calibrations/{{run_id}}/cancel"),
            ("POST", f"{API}/calibrations/{{run_id}}/apply"),
            ("GET", f"{API}/offsets"), ("POST", f"{API}/offsets/rollback")} <= set(protected)
    with httpx.Client(base_url=daemon.base, timeout=10.0) as c:
        for method, path in protected:
            for headers in ({}, {"Authorization": "Bearer wrong"},
                            {"Authorization": "Basic dXNlcjpwdw=="}):
                r = c.request(method, _fill(path), json={}, headers=headers)
                assert r.status_code == 401, (method, path, headers, r.text)
                assert r.headers["content-type"] == "application/json"
                body = r.json()
                assert body["field"] == "Authorization" and "Authorization" in body["message"]
                assert r.headers["www-authenticate"] == "Bearer"
        # the open one stays open
        assert c.get(f"{API}/health").status_code == 200


def test_the_schema_documents_the_error_bodies(daemon: Daemon) -> None:
    """The errors as sent ({"message", "field"|"state"}), not FastAPI's default 422 body:
    what lets schemathesis hold every error answer to the schema."""
    spec = httpx.get(daemon.base + "/openapi.json").json()
    op = spec["paths"][f"{API}/offsets/rollback"]["post"]
    for status in ("401", "404", "409", "422"):
        ref = op["responses"][status]["content"]["application/json"]["schema"]["$ref"]
        assert ref.endswith("/ErrorOut"), (status, ref)
    assert "HTTPValidationError" not in str(spec["paths"])


def test_what_the_schema_allows_is_accepted_and_what_it_refuses_too() -> None:
    """schemathesis' ST202 (a schema-valid request rejected): the one refused combination
    of a trigger is in its schema, and a version 3.0 is the integer JSON Schema says."""
    import jsonschema
    from pydantic import ValidationError

    from uscald.service.models import CalibrationRequest, RollbackRequest

    trigger = CalibrationRequest.model_json_schema()
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"dry_run": True, "apply": "auto"}, trigger)
    for ok in ({}, {"dry_run": True}, {"apply": "auto"}, {"dry_run": False, "apply": "auto"}):
        jsonschema.validate(ok, trigger)
        CalibrationRequest.model_validate(ok)
    rollback = RollbackRequest.model_json_schema()
    assert rollback["properties"]["version"]["minimum"] == 0
    jsonschema.validate({"version": 3.0}, rollback)
    assert RollbackRequest.model_validate({"version": 3.0}).version == 3
    for bad in ({"version": -1}, {"version": 2.5}, {"version": "3"}, {"version": True}):
        with pytest.raises(ValidationError):
            RollbackRequest.model_validate(bad)
