"""One careful HTTP client for every online service afford talks to.

Retries with exponential backoff and full jitter on timeouts, dropped or
truncated connections, bodies that do not decode (a corrupt gzip stream), 429
(honouring ``Retry-After``) and 5xx; a request-rate limit; credentials rejected
(401/403) become :class:`AuthError` at once, another 4xx becomes
:class:`HTTPStatusError` at once (permanent: not a network problem), and a
service that cannot be reached becomes :class:`NetworkError` with one line that
says so. A URL that is not ``http(s)://`` is an :class:`InputError`. Secrets
passed in ``params`` or ``headers``, in the URL's query or as its
``user:password@`` are never part of an error message.
"""

from __future__ import annotations

import math
import random
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from email.utils import parsedate_to_datetime
from typing import Any

import httpx

from afford._errors import AuthError, BadURLError, HTTPStatusError, InputError, NetworkError

RETRY_STATUS = frozenset({408, 425, 429, 500, 502, 503, 504})
_SECRET_KEYS = ("access_token", "token", "key", "authorization", "api_key")


@dataclass(frozen=True)
class HttpConfig:
    """How patiently to talk to a service.

    Attributes
    ----------
    timeout_s
        Limit on one request attempt, seconds: from sending the request to the
        last byte of the body (checked between the chunks of the body; a single
        wait for the server is limited to it as well). An attempt that runs
        past it is retried like any timeout.
    retries
        Further attempts after the first one fails for a transient reason.
    backoff_s
        Base delay; attempt ``k`` waits a random time in ``[0, backoff_s * 2**k]``.
    max_backoff_s
        Upper bound on a single wait (also caps ``Retry-After``, which may be
        seconds or an HTTP date; a negative or unreadable one is ignored).
    rate_per_s
        Most requests started per second (0: unlimited).
    user_agent
        Sent with every request; services such as Overpass ask for one.
    """

    timeout_s: float = 30.0
    retries: int = 4
    backoff_s: float = 1.0
    max_backoff_s: float = 60.0
    rate_per_s: float = 0.0
    user_agent: str = "afford/0.1 (+https://github.com/afford; research)"

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.retries, int) and not isinstance(self.retries, bool) and self.retries >= 0):
            problems.append(f"retries must be an integer >= 0, got {self.retries!r}")
        for name, low in (("timeout_s", "> 0"), ("backoff_s", ">= 0"), ("max_backoff_s", ">= 0"), ("rate_per_s", ">= 0")):
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
            if not ok or (value <= 0 if low == "> 0" else value < 0):
                problems.append(f"{name} must be a finite number {low}, got {value!r}")
        if problems:
            raise InputError("; ".join(problems))


class HttpClient:
    """A retrying, rate-limited wrapper around :class:`httpx.Client`.

    Parameters
    ----------
    service
        Name used in error messages ("Overpass", "Mapillary").
    config
        Timeouts, retries and rate; see :class:`HttpConfig`.
    sleep
        Injected for tests; defaults to :func:`time.sleep`.
    transport
        Optional httpx transport (tests use a mock transport or a local server).
    is_auth_failure
        Optional test of a non-2xx response for a service's own way of saying
        "bad credentials" (Mapillary answers 400 with an OAuthException body);
        a match becomes :class:`AuthError` like 401/403.
    """

    def __init__(
        self,
        service: str,
        config: HttpConfig = HttpConfig(),
        *,
        sleep: Callable[[float], None] = time.sleep,
        transport: httpx.BaseTransport | None = None,
        headers: Mapping[str, str] | None = None,
        is_auth_failure: Callable[[httpx.Response], bool] | None = None,
    ) -> None:
        self.service = service
        self._is_auth_failure = is_auth_failure
        self.config = config
        self._sleep = sleep
        self._lock = threading.Lock()
        self._next_slot = 0.0
        self._client = httpx.Client(
            timeout=httpx.Timeout(config.timeout_s),
            headers={"User-Agent": config.user_agent, **(headers or {})},
            transport=transport,
            follow_redirects=True,
        )

    def close(self) -> None:
        self._client.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _wait_for_rate(self) -> None:
        if self.config.rate_per_s <= 0:
            return
        with self._lock:
            now = time.monotonic()
            start = max(now, self._next_slot)
            self._next_slot = start + 1.0 / self.config.rate_per_s
        if start > now:
            self._sleep(start - now)

    def _backoff(self, attempt: int, retry_after: str | None) -> float:
        wait = _retry_after_s(retry_after)
        if wait is not None:
            return min(wait, self.config.max_backoff_s)
        cap = min(self.config.backoff_s * (2**attempt), self.config.max_backoff_s)
        return random.uniform(0.0, cap)

    def _attempt(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        """One attempt: the response with its whole body read within ``config.timeout_s``."""
        deadline = time.monotonic() + self.config.timeout_s
        with self._client.stream(method, url, **kwargs) as response:
            response.stream = _DeadlineStream(response.stream, deadline, response.request)
            response.read()
        return response

    def request(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        """Send a request; return a 2xx response with its body fully read.

        Raises
        ------
        AuthError
            On 401 or 403.
        HTTPStatusError
            On another 4xx (except 408, 425 and 429, which are retried): the
            service is up but refuses this request for good.
        NetworkError
            When the service stays unreachable or keeps failing after
            ``config.retries`` retries.
        InputError
            When ``url`` is not an ``http://`` or ``https://`` URL.
        """
        where = _redact(url)
        last_problem = "no attempt made"
        for attempt in range(self.config.retries + 1):
            self._wait_for_rate()
            retry_after = None
            try:
                response = self._attempt(method, url, **kwargs)
            except httpx.TimeoutException:
                last_problem = f"timed out after {self.config.timeout_s:g} s"
            except httpx.ConnectError:
                last_problem = "cannot connect (offline, or the host is down)"
            except (httpx.UnsupportedProtocol, httpx.InvalidURL, UnicodeError) as exc:  # UnicodeError: a host IDNA refuses
                raise BadURLError(f"{self.service}: {where!r} is not a usable URL ({exc}); "
                                  "it needs http:// or https:// and a host") from None
            except (httpx.RemoteProtocolError, httpx.NetworkError) as exc:
                last_problem = f"connection broke off ({type(exc).__name__})"
            except httpx.DecodingError:
                last_problem = "the body did not decode (corrupt compressed data)"
            except httpx.HTTPError as exc:  # proxy errors, too many redirects...: retrying will not help
                raise NetworkError(f"{self.service} failed for {where}: {type(exc).__name__}: {exc}") from None
            else:
                if response.status_code in (401, 403) or (
                    not response.is_success and self._is_auth_failure is not None and self._is_auth_failure(response)
                ):
                    raise AuthError(
                        f"{self.service} rejected the credentials (HTTP {response.status_code}) for {where}; "
                        "check the access token (it is not shown here)"
                    )
                if response.is_success:
                    return response
                if response.status_code not in RETRY_STATUS:
                    message = f"{self.service} answered HTTP {response.status_code} for {where}: {_snippet(response)}"
                    if 400 <= response.status_code < 500:
                        raise HTTPStatusError(message, status_code=response.status_code)
                    raise NetworkError(message)
                last_problem = f"HTTP {response.status_code}"
                retry_after = response.headers.get("Retry-After")
            if attempt < self.config.retries:
                self._sleep(self._backoff(attempt, retry_after))
        raise NetworkError(
            f"{self.service} failed for {where} after {self.config.retries + 1} attempts: {last_problem}"
        )

    def get(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.request("GET", url, **kwargs)

    def post(self, url: str, **kwargs: Any) -> httpx.Response:
        return self.request("POST", url, **kwargs)


class _DeadlineStream(httpx.SyncByteStream):
    """A response body that raises :class:`httpx.ReadTimeout` once ``deadline`` (monotonic) has passed.

    Each read is bounded by the client's read timeout; this bounds the whole
    body, so a server that drips a byte at a time cannot hold an attempt forever.
    """

    def __init__(self, inner: httpx.SyncByteStream, deadline: float, request: httpx.Request) -> None:
        self._inner = inner
        self._deadline = deadline
        self._request = request

    def __iter__(self) -> Iterator[bytes]:
        self._check()
        for chunk in self._inner:
            self._check()
            yield chunk

    def _check(self) -> None:
        if time.monotonic() > self._deadline:
            raise httpx.ReadTimeout("the attempt ran past its time limit", request=self._request)

    def close(self) -> None:
        self._inner.close()


def _retry_after_s(value: str | None, *, now: datetime | None = None) -> float | None:
    """Seconds to wait from a ``Retry-After`` header (seconds or an HTTP date), or ``None`` to ignore it.

    A date in the past gives 0; a negative, non-finite or unreadable value is ignored.
    """
    if value is None:
        return None
    text = value.strip()
    try:
        seconds = float(text)
    except ValueError:
        try:
            when = parsedate_to_datetime(text)
        except (TypeError, ValueError, IndexError, OverflowError):
            return None
        if when.tzinfo is None:  # "-0000": UTC by RFC 5322
            when = when.replace(tzinfo=UTC)
        seconds = max(0.0, (when - (now or datetime.now(UTC))).total_seconds())
    if not math.isfinite(seconds) or seconds < 0:
        return None
    return seconds


def _redact(url: str) -> str:
    """The URL without ``user:password@``, query string and fragment, so no credential reaches a message or a log."""
    base = url.split("#", 1)[0].split("?", 1)[0]
    scheme, sep, rest = base.partition("://")
    netloc, slash, path = rest.partition("/")
    if sep and "@" in netloc:
        base = f"{scheme}://{netloc.rpartition('@')[2]}{slash}{path}"
    return base


def _snippet(response: httpx.Response, limit: int = 160) -> str:
    text = response.text.strip().replace("\n", " ")
    for key in _SECRET_KEYS:
        if key in text.lower():
            return "(body withheld: it may contain a credential)"
    return text[:limit] + ("..." if len(text) > limit else "")
