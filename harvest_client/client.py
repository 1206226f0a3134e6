"""HarvestClient: typed methods for every route of the harvest API (SPEC §9).

- Results are the models the service sends (harvest_wire: EvaluationPublic with its Report, ...), so a
  field renamed on the server is a validation error here, not a silent None.
- Every error is a typed ApiError (harvest_client.errors) with the problem's detail and, for a
  422, the offending fields' paths.
- Reads, and submissions (which always carry an Idempotency-Key, so that a retry returns the
  job the first attempt created), are retried on connection errors, 429 and 502/503/504,
  honouring Retry-After; an upload is retried only on a connection error before any answer
  (harvest_client.transport).
- wait() polls at the server's Retry-After and returns on every terminal status: succeeded,
  failed and cancelled (a failed gate is `succeeded` with verdict `failed`).
"""

from __future__ import annotations

import hashlib
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from pydantic import BaseModel, TypeAdapter

from harvest_client.errors import WaitTimeout
from harvest_client.transport import iter_pages, new_http_client, parse_answer, path_segment, retry_after, send
from harvest_wire.scenario import Scenario
from harvest_wire.schemas import (
    EvaluationCheck,
    EvaluationPublic,
    EvaluationSummary,
    Health,
    Page,
    PolicyPublic,
    PresetPublic,
    Readiness,
    ScenarioPublic,
)

if TYPE_CHECKING:  # httpx is imported when a client is made (transport.new_http_client)
    import httpx

M = TypeVar("M", bound=BaseModel)

TERMINAL = frozenset({"succeeded", "failed", "cancelled"})

ProgressCallback = Callable[[EvaluationPublic], None]


class HarvestClient:
    """A client for one server and one API key; use as a context manager (or call close()).

    Args:
        base_url: the server, e.g. http://127.0.0.1:8000 (`harvest serve`).
        token: an API key (`harvest apikey create --name NAME`); None for the probes only.
        timeout: seconds per HTTP request.
        retries: further attempts of a read or a submission on a connection error, 429 or
            502/503/504 (honouring Retry-After; `backoff` seconds, doubling, otherwise).
        http: any httpx.Client to send through instead of one of our own (FastAPI's
            TestClient is one: the app then runs in process, which is how the tests drive it).
        sleep: how to wait between attempts (tests pass a recorder).

    Every method returns the wire's model of the answer (harvest_wire.schemas) and raises an
    ApiError subclass (harvest_client.errors) for a problem answer, TransportError when the
    server cannot be reached.

    Example:
        >>> import httpx
        >>> from harvest_client import HarvestClient, NotFound
        >>> def api(request: httpx.Request) -> httpx.Response:  # a stand-in for the server
        ...     if request.url.path == "/healthz":
        ...         return httpx.Response(200, json={"status": "ok"})
        ...     problem = {"title": "Not Found", "status": 404, "detail": "no such evaluation"}
        ...     return httpx.Response(404, json=problem, headers={"Content-Type": "application/problem+json"})
        >>> http = httpx.Client(base_url="http://harvest.test", transport=httpx.MockTransport(api))
        >>> with HarvestClient(token="hvst_example", http=http) as client:
        ...     print(client.healthz().status)
        ...     try:
        ...         client.get_evaluation("ev_00000000000000000000000000")
        ...     except NotFound as exc:
        ...         print(exc.status, exc.detail)
        ok
        404 no such evaluation
    """

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        token: str | None = None,
        *,
        timeout: float = 30.0,
        retries: int = 4,
        backoff: float = 0.5,
        http: httpx.Client | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self._own = http is None
        self._http = http or new_http_client(base_url.rstrip("/"), timeout)
        self._headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.retries = retries
        self.backoff = backoff
        self._sleep = sleep

    def __enter__(self) -> HarvestClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._own:
            self._http.close()

    # ------------------------------------------------------------------ transport

    def _request(self, method: str, path: str, *, retry: bool = True, **kwargs: Any) -> httpx.Response:
        """One call, retried (when `retry`) on what a later attempt may get past; typed
        errors for every problem answer."""
        headers = {**self._headers, **kwargs.pop("headers", {})}
        return send(
            self._http,
            method,
            path,
            headers=headers,
            retry=retry,
            retries=self.retries,
            backoff=self.backoff,
            sleep=self._sleep,
            **kwargs,
        )

    def _get(self, path: str, model: type[M], **params: Any) -> M:
        response = self._request("GET", path, params={k: v for k, v in params.items() if v is not None})
        return parse_answer(model, response)

    # ------------------------------------------------------------------ health

    def healthz(self) -> Health:
        return self._get("/healthz", Health)

    def readyz(self) -> Readiness:
        """Readiness; a 503 (database down) raises ServerError after the retries."""
        return self._get("/readyz", Readiness)

    def metrics(self) -> str:
        """The Prometheus text exposition."""
        return self._request("GET", "/metrics").text

    # ------------------------------------------------------------------ scenarios

    def list_presets(self) -> list[PresetPublic]:
        return TypeAdapter(list[PresetPublic]).validate_python(self._request("GET", "/v1/presets").json())

    def get_preset(self, name: str) -> PresetPublic:
        return self._get(f"/v1/presets/{path_segment(name)}", PresetPublic)

    def create_scenario(self, scenario: Scenario | Mapping[str, Any]) -> ScenarioPublic:
        body = scenario.model_dump(mode="json") if isinstance(scenario, Scenario) else dict(scenario)
        # Creating a scenario twice makes two equal rows, harmless: safe to retry.
        return parse_answer(ScenarioPublic, self._request("POST", "/v1/scenarios", json=body))

    def list_scenarios(self, *, limit: int | None = None, cursor: str | None = None) -> Page[ScenarioPublic]:
        return self._get("/v1/scenarios", Page[ScenarioPublic], limit=limit, cursor=cursor)

    def iter_scenarios(self, page_size: int = 200) -> Iterator[ScenarioPublic]:
        return iter_pages(lambda cursor: self.list_scenarios(limit=page_size, cursor=cursor))

    def get_scenario(self, scenario_id: str) -> ScenarioPublic:
        return self._get(f"/v1/scenarios/{path_segment(scenario_id)}", ScenarioPublic)

    def find_scenario(self, sha256: str) -> ScenarioPublic | None:
        """This token's newest scenario with this content (sha256 of its canonical JSON)."""
        return next((s for s in self.iter_scenarios() if s.sha256 == sha256), None)

    # ------------------------------------------------------------------ policies

    def upload_policy(
        self,
        file: str | Path | bytes,
        filename: str | None = None,
        *,
        action_head: str | None = None,
        name: str | None = None,
        version: str | None = None,
    ) -> PolicyPublic:
        """Upload a bundle, or an ONNX graph (a filename ending in .onnx) that the service converts
        with `action_head` (default polar_clip); a path or its bytes. `name` and `version` tag it
        (harvest_wire.policy's rules; a version needs a name). A new row, except where this file
        is already the policy of that name and version (then that row; another file under them
        is a Conflict); see ensure_policy."""
        data = Path(file).read_bytes() if isinstance(file, str | Path) else file
        shown = filename or (Path(file).name if isinstance(file, str | Path) else "policy.safetensors")
        files = {"file": (shown, data, "application/octet-stream")}
        given = {"action_head": action_head, "name": name, "version": version}
        fields = {k: v for k, v in given.items() if v is not None}
        # Not retried on an answer: a 5xx may come after the row was written.
        return parse_answer(PolicyPublic, self._request("POST", "/v1/policies", files=files, data=fields, retry=False))

    def list_policies(
        self,
        *,
        limit: int | None = None,
        cursor: str | None = None,
        name: str | None = None,
        version: str | None = None,
    ) -> Page[PolicyPublic]:
        """This token's policies, newest first; `name` (and `version`) keep those tagged so."""
        return self._get("/v1/policies", Page[PolicyPublic], limit=limit, cursor=cursor, name=name, version=version)

    def iter_policies(
        self, page_size: int = 200, *, name: str | None = None, version: str | None = None
    ) -> Iterator[PolicyPublic]:
        return iter_pages(lambda cursor: self.list_policies(limit=page_size, cursor=cursor, name=name, version=version))

    def get_policy(self, policy_id: str) -> PolicyPublic:
        return self._get(f"/v1/policies/{path_segment(policy_id)}", PolicyPublic)

    def find_policy(self, sha256: str) -> PolicyPublic | None:
        """This token's newest policy with these bytes (policies are content-addressed)."""
        return next((p for p in self.iter_policies() if p.sha256 == sha256), None)

    def ensure_policy(
        self,
        file: str | Path | bytes,
        filename: str | None = None,
        *,
        name: str | None = None,
        version: str | None = None,
    ) -> tuple[PolicyPublic, bool]:
        """(policy, uploaded): the policy already uploaded with these exact bytes (and these
        tags, when given), or a new upload; a CI job that re-runs on the same file then uploads
        nothing."""
        data = Path(file).read_bytes() if isinstance(file, str | Path) else file
        sha256 = hashlib.sha256(data).hexdigest()
        if name is None:
            found = self.find_policy(sha256)
        else:
            tagged = self.iter_policies(name=name, version=version)
            found = next((p for p in tagged if p.sha256 == sha256 and p.version == version), None)
        if found is not None:
            return found, False
        shown = filename or (Path(file).name if isinstance(file, str | Path) else None)
        return self.upload_policy(data, shown, name=name, version=version), True

    # ------------------------------------------------------------------ evaluations

    def create_evaluation(
        self,
        scenario: str,
        policy: str,
        *,
        idempotency_key: str | None = None,
        **request: Any,
    ) -> EvaluationPublic:
        """Queue an evaluation (`scenario`: an id or preset:NAME; `request`: the keywords of
        evaluation_body). Retries send the same Idempotency-Key (a fresh one unless given), so
        they return the job already made."""
        body = evaluation_body(scenario, policy, **request)
        key = idempotency_key or f"harvest-client-{uuid.uuid4()}"
        response = self._request("POST", "/v1/evaluations", json=body, headers={"Idempotency-Key": key})
        return parse_answer(EvaluationPublic, response)

    def check_evaluation(self, scenario: str, policy: str = "", **request: Any) -> EvaluationCheck:
        """Every check the submission would pass, nothing queued: the request as it would run
        and the cost model's estimate (`policy` empty: the checks that need no policy, so one
        can check before uploading it; no estimate)."""
        body = evaluation_body(scenario, policy, **request)
        return parse_answer(EvaluationCheck, self._request("POST", "/v1/evaluations/check", json=body))

    def list_evaluations(
        self,
        *,
        status: str | None = None,
        policy: str | None = None,
        limit: int | None = None,
        cursor: str | None = None,
    ) -> Page[EvaluationSummary]:
        return self._get(
            "/v1/evaluations", Page[EvaluationSummary], status=status, policy=policy, limit=limit, cursor=cursor
        )

    def iter_evaluations(
        self, *, status: str | None = None, policy: str | None = None, page_size: int = 200
    ) -> Iterator[EvaluationSummary]:
        return iter_pages(
            lambda cursor: self.list_evaluations(status=status, policy=policy, limit=page_size, cursor=cursor)
        )

    def get_evaluation(self, evaluation_id: str) -> EvaluationPublic:
        return self._get(f"/v1/evaluations/{path_segment(evaluation_id)}", EvaluationPublic)

    def cancel_evaluation(self, evaluation_id: str) -> EvaluationPublic:
        """Cancel (idempotent on the server: retried like a read)."""
        return parse_answer(
            EvaluationPublic, self._request("POST", f"/v1/evaluations/{path_segment(evaluation_id)}/cancel")
        )

    def get_junit(self, evaluation_id: str) -> bytes:
        """The gate's checks as JUnit XML (Conflict until succeeded, or without a gate)."""
        return self._request("GET", f"/v1/evaluations/{path_segment(evaluation_id)}/junit").content

    def get_episodes_csv(self, evaluation_id: str, *, attack: str | None = None, epsilon: float | None = None) -> str:
        """The per-episode outcomes of the evaluation's conditions (those `attack` and
        `epsilon` pick, or all) as CSV: attack, epsilon, episode, ect, completed, steps,
        hover_time, travel_time (Conflict until succeeded; NotFound for a condition it lacks)."""
        params = {k: v for k, v in (("attack", attack), ("epsilon", epsilon)) if v is not None}
        path = f"/v1/evaluations/{path_segment(evaluation_id)}/episodes.csv"
        return self._request("GET", path, params=params).text

    def wait(
        self,
        evaluation_id: str,
        *,
        timeout: float | None = None,
        on_progress: ProgressCallback | None = None,
        default_interval: float = 1.0,
        max_interval: float = 30.0,
    ) -> EvaluationPublic:
        """Poll until the job is succeeded, failed or cancelled and return it (check its
        `status` and `verdict`); WaitTimeout after `timeout` seconds (None: no limit)."""
        start = time.monotonic()
        path = f"/v1/evaluations/{path_segment(evaluation_id)}"
        while True:
            response = self._request("GET", path)
            job = parse_answer(EvaluationPublic, response)
            if on_progress is not None:
                on_progress(job)
            if job.status.value in TERMINAL:
                return job
            pause = min(max_interval, retry_after(response, default_interval))
            if timeout is not None and time.monotonic() - start + pause > timeout:
                raise WaitTimeout(evaluation_id, job.status.value, timeout)
            self._sleep(pause)


def evaluation_body(
    scenario: str,
    policy: str,
    *,
    attacks: list[str] | None = None,
    epsilons: list[float] | None = None,
    episodes: int | None = 100,
    seed: int | None = 0,
    gate: Mapping[str, Any] | None = None,
    attack_settings: Mapping[str, Mapping[str, Any]] | None = None,
    reference: bool = False,
    radius: Mapping[str, Any] | None = None,
    baseline: str | None = None,
    attack_epsilons: Mapping[str, list[float]] | None = None,
    certify_ect: bool = False,
) -> dict[str, Any]:
    """The EvaluationCreate body. `episodes` or `seed` None: not sent (the server's default,
    or the baseline's); `baseline`: an evaluation id to compare against; `attack_epsilons` gives
    an attack its own epsilons (e.g. {"delay": [1, 2]}, SPEC §6b)."""
    body: dict[str, Any] = {
        "scenario": scenario,
        "policy": policy,
        "attacks": list(attacks or []),
        "epsilons": list(epsilons or []),
    }
    optional = {"episodes": episodes, "seed": seed, "baseline": baseline}
    body.update({name: value for name, value in optional.items() if value is not None})
    if gate is not None:
        body["gate"] = dict(gate)
    if attack_settings is not None:
        body["attack_settings"] = {k: dict(v) for k, v in attack_settings.items()}
    if reference:
        body["reference"] = True
    if radius is not None:
        body["radius"] = dict(radius)
    if attack_epsilons is not None:
        body["attack_epsilons"] = {k: list(v) for k, v in attack_epsilons.items()}
    if certify_ect:
        body["certify_ect"] = True
    return body
