"""HTTP client of the backend's device API (``docs/device-api.md``), bearer-token auth.

Every call that gets an HTTP answer returns an :class:`ApiResponse` (whatever its status);
a network failure raises :class:`LinkError`. A successful answer (2xx) touches the
:class:`~bridge.safety.LinkMonitor`: it is what "contact with the backend" means.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Protocol

import httpx

from bridge.safety import LinkMonitor

log = logging.getLogger(__name__)
API = "/api/v1/device"
BRIDGE_VERSION = "0.1.0"
CONNECT_TIMEOUT_S = 1.0
"""The bridge's longest wait for a TCP connection to the backend (s)."""
LINK_RETRIES = 2
"""Immediate retries of a call whose connection failed (refused, reset, closed): the API
process that held it may have died; the same URL reaches another one at once."""
RETRIED_AT_ONCE = (httpx.NetworkError, httpx.RemoteProtocolError, httpx.ConnectTimeout)
"""Connection failures retried at once; a read timeout is not (the backend is slow, not gone:
the caller's backoff applies)."""


class LinkError(ConnectionError):
    """The backend could not be reached (or the connection broke)."""


@dataclass(frozen=True)
class ApiResponse:
    """Status code, decoded JSON body (None for an empty body) and the answer's
    ``Retry-After`` in seconds (None when absent or not a number of seconds)."""

    status: int
    body: Any
    retry_after_s: float | None = None

    @property
    def ok(self) -> bool:
        """2xx."""
        return 200 <= self.status < 300

    @property
    def retryable(self) -> bool:
        """5xx (a 503 of a busy server included) and 429 may be retried unchanged; other 4xx
        must not."""
        return self.status >= 500 or self.status == 429

    def detail(self) -> str:
        """The error message of the answer."""
        if isinstance(self.body, dict) and "detail" in self.body:
            return f"{self.status}: {self.body['detail']}"
        return f"{self.status}: {self.body!r}"


def retry_after_s(header: str | None) -> float | None:
    """A ``Retry-After`` header's delay in seconds (the delta-seconds form), else None."""
    if header is None:
        return None
    try:
        value = float(header.strip())
    except ValueError:
        return None  # an HTTP date: the backend never sends one
    return value if 0 <= value < float("inf") else None


class DeliveryApi(Protocol):
    """The two calls the uploader needs (so it can be tested against any implementation)."""

    def put_chunk(self, run_id: int, seq: int, body: dict[str, Any]) -> ApiResponse:
        """``PUT runs/{run_id}/chunks/{seq}``."""
        ...

    def finish(self, run_id: int, report: dict[str, Any]) -> ApiResponse:
        """``POST runs/{run_id}/finish``."""
        ...


class BackendClient:
    """One HTTP connection pool to the backend; use one instance per thread.

    Parameters
    ----------
    base_url : e.g. ``http://127.0.0.1:8000``.
    token : the device's API token.
    link : touched on every 2xx answer.
    timeout_s : per-request timeout, on top of a long poll's ``wait_s``.
    connect_timeout_s : the longest wait for a connection (a loopback or LAN backend accepts
        in milliseconds; a dead host must not eat the link rule's 3 s).
    link_retries : immediate retries of a call whose connection was refused, reset or closed
        (:data:`RETRIED_AT_ONCE`), each on a fresh connection to the same URL: behind a
        proxy or ``nmes serve --workers N`` the next connection reaches a live API process.
        Every device call is idempotent, so a blind retry is safe.
    """

    def __init__(self, base_url: str, token: str, *, link: LinkMonitor | None = None,
                 timeout_s: float = 5.0, connect_timeout_s: float = CONNECT_TIMEOUT_S,
                 link_retries: int = LINK_RETRIES) -> None:
        self.base_url = base_url.rstrip("/")
        self.link = link
        self.timeout_s = timeout_s
        self.connect_timeout_s = min(connect_timeout_s, timeout_s)
        self.link_retries = link_retries
        self._http = httpx.Client(base_url=self.base_url,
                                  timeout=httpx.Timeout(timeout_s, connect=self.connect_timeout_s),
                                  headers={"Authorization": f"Bearer {token}"})

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def request(self, method: str, path: str, *, json: Any = None, params: Any = None,
                extra_timeout_s: float = 0.0) -> ApiResponse:
        """One call under ``/api/v1/device``; raises :class:`LinkError` on network failure
        (after ``link_retries`` immediate retries of a refused, reset or closed connection)."""
        timeout = httpx.Timeout(self.timeout_s + extra_timeout_s, connect=self.connect_timeout_s)
        for attempt in range(self.link_retries + 1):
            try:
                r = self._http.request(method, API + path, json=json, params=params,
                                       timeout=timeout)
                break
            except RETRIED_AT_ONCE as exc:
                if attempt == self.link_retries:
                    raise LinkError(f"{method} {path}: {exc!r}") from exc
                log.info("%s %s: connection failed (%r); retrying at once", method, path, exc)
            except httpx.HTTPError as exc:  # a timeout: the backend is there but slow
                raise LinkError(f"{method} {path}: {exc!r}") from exc
        try:
            body = r.json() if r.content else None
        except ValueError:
            body = r.text
        resp = ApiResponse(r.status_code, body, retry_after_s(r.headers.get("retry-after")))
        if resp.ok and self.link is not None:
            self.link.touch()
        return resp

    def heartbeat(self, state: str, run_id: int | None = None) -> ApiResponse:
        """``POST heartbeat``."""
        return self.request("POST", "/heartbeat", json={
            "bridge_version": BRIDGE_VERSION, "state": state, "run_id": run_id})

    def next_run(self, wait_s: float) -> ApiResponse:
        """``GET runs/next?wait_s=`` (long poll): 200 with a plan or 204."""
        return self.request("GET", "/runs/next", params={"wait_s": wait_s},
                            extra_timeout_s=wait_s)

    def started(self, run_id: int) -> ApiResponse:
        """``POST runs/{id}/started``."""
        return self.request("POST", f"/runs/{run_id}/started", json={})

    def commands(self, run_id: int, wait_s: float) -> ApiResponse:
        """``GET runs/{id}/commands?wait_s=`` (long poll)."""
        return self.request("GET", f"/runs/{run_id}/commands", params={"wait_s": wait_s},
                            extra_timeout_s=wait_s)

    def put_chunk(self, run_id: int, seq: int, body: dict[str, Any]) -> ApiResponse:
        """``PUT runs/{id}/chunks/{seq}`` (idempotent)."""
        return self.request("PUT", f"/runs/{run_id}/chunks/{seq}", json=body)

    def finish(self, run_id: int, report: dict[str, Any]) -> ApiResponse:
        """``POST runs/{id}/finish`` (idempotent for the same report)."""
        return self.request("POST", f"/runs/{run_id}/finish", json=report)
