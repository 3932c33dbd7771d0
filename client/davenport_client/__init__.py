"""A small client for the Davenport service that needs only httpx (no numpy, torch or MuJoCo).

The ``davenport-client`` distribution (``pip install ./client`` from a checkout): a
robot, a laptop or an evaluation box installs it, with httpx as its one dependency, and
calls the service; the training stack stays on the server. The server's project
re-exports it as ``service.client`` (the same code, not a copy).

Every call has a timeout; a 503 with
``Retry-After`` (queue full, still starting) is retried after that many seconds
until the call's retry deadline, as are refused connections; anything else that
is not a 2xx raises ``ServiceError`` with the server's code, message and field.
What fails on this side raises a ``ServiceError`` too, never httpx's or json's own:
``ServiceTimeout`` (no answer within the call's timeout), ``ServiceUnreachable``,
``ServiceError`` code ``transport_error`` (the connection broke), and
``InvalidRequest`` (also a ``ValueError``: a NaN or infinity in a body, an API key
that is not printable ASCII).

    with Client("http://127.0.0.1:8000") as c:
        rec = c.episode(rotation=euler("zxz", [0.5, 1.0, 0.0]), seed=3, steps_per_stage=100)
        print(rec["success"], rec["angle_error"])
"""

from __future__ import annotations

import json as json_module
import time
from collections.abc import Mapping, Sequence
from typing import Any, Literal, TypedDict

import httpx

DEFAULT_TIMEOUT = 120.0
DEFAULT_RETRY_DEADLINE = 60.0
MAX_RETRY_SLEEP = 10.0

Json = dict[str, Any]
RotationLike = Json | Sequence[float]
"""A rotation object (``{"euler": ...}``) or a bare quaternion [w, x, y, z]."""


# ------------------------------------------------------------------ rotation objects
def quaternion(w: float, x: float, y: float, z: float) -> Json:
    return {"quaternion": [float(w), float(x), float(y), float(z)]}


def euler(sequence: str, angles: Sequence[float], degrees: bool = False) -> Json:
    """scipy's convention: lower case extrinsic (world axes), upper case intrinsic."""
    return {"euler": {"sequence": sequence, "angles": [float(a) for a in angles],
                      "degrees": degrees}}


def rotvec(vector: Sequence[float]) -> Json:
    return {"rotvec": [float(v) for v in vector]}


def matrix(rows: Sequence[Sequence[float]]) -> Json:
    return {"matrix": [[float(v) for v in row] for row in rows]}


def _rotation(value: RotationLike | None) -> Json | None:
    if value is None or isinstance(value, dict):
        return value
    return {"quaternion": [float(v) for v in _plain(value)]}


def _plain(value: Any) -> Any:
    """Lists from array-likes (numpy arrays, tuples) without importing numpy."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


# ------------------------------------------------------------------ response types
class StageResult(TypedDict):
    axis: str | None
    angle: float
    goal: list[float]
    model: str
    steps: int
    success: bool
    angle_error: float
    attempt: int
    move: str
    """"whole", "halves", "other_way", "out_and_back" or "hold"."""
    part: int
    """0, or 1 for the second turn of a two-turn move."""


class EpisodeResult(TypedDict):
    success: bool
    """Within 0.1 rad of the target, not dropped, held for the episode's last 25 steps."""
    readout: str
    held_steps: int
    paper_success: bool
    angle_error: float
    steps: int
    dropped: bool
    seed: int
    sequence: str
    target: list[float]
    initial: list[float]
    stages: list[StageResult]
    trajectory: dict[str, list[list[float]]] | None
    models: dict[str, str]
    reason: str | None
    """Why a converge episode stopped early (a re-plan needed a stage no loaded primitive
    runs); None when it ran its course."""
    elapsed_s: float


class DecomposeResult(TypedDict):
    sequence: str
    axes: list[list[float]]
    angles: list[float]
    initial: list[float]
    target: list[float]
    relative: list[float]
    n_rotations: int
    stages: list[dict[str, Any]]
    recomposition_error: float
    elapsed_s: float


class ActResult(TypedDict):
    model: str
    sha256: str
    action: list[float] | list[list[float]]
    elapsed_s: float


class ModelInfo(TypedDict):
    name: str
    task: str
    axis: str | None
    env_steps: int | None
    budget_env_steps: int | None
    success: float | None
    evaluated_episodes: int | None
    untrained: bool
    sha256: str
    versions: dict[str, str]


# ------------------------------------------------------------------ errors
class ServiceError(Exception):
    """A call that failed: a non-2xx answer (``status``, and the server's ``code``,
    ``message`` and ``field``), or, with ``status`` 0, one that got no answer."""

    def __init__(self, status: int, code: str, message: str, field: str | None = None) -> None:
        where = f" [{field}]" if field else ""
        super().__init__(f"{status} {code}{where}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.field = field


class ServiceUnavailable(ServiceError):
    """Still 503 when the retry deadline ran out (busy, starting, or not rendering)."""


class ServiceUnreachable(ServiceError):
    """No connection could be made before the retry deadline."""


class ServiceTimeout(ServiceError):
    """No answer within the call's timeout (status 0, code 'timeout'); the server may still
    be working on it, and stops once it sees the connection closed."""


class InvalidRequest(ServiceError, ValueError):
    """Nothing was sent: the request cannot be written (status 0, code 'invalid_request'),
    e.g. a NaN in a body (JSON has none) or a non-ASCII API key (a header carries bytes)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(0, "invalid_request", message, field)


def _encode(body: Json | None) -> bytes | None:
    """The body as JSON, refusing NaN and infinity (which the server refuses too)."""
    if body is None:
        return None
    try:
        return json_module.dumps(body, allow_nan=False, separators=(",", ":")).encode()
    except ValueError as exc:  # "Out of range float values are not JSON compliant"
        raise InvalidRequest(f"the request body has a NaN or infinite number: {exc}") from None
    except TypeError as exc:
        raise InvalidRequest(f"the request body is not JSON: {exc}") from None


def _error(response: httpx.Response) -> ServiceError:
    try:
        detail = response.json()["error"]
        code, message, field = str(detail["code"]), str(detail["message"]), detail.get("field")
    except (ValueError, KeyError, TypeError):
        code, message, field = "http_error", response.text[:500] or response.reason_phrase, None
    cls = ServiceUnavailable if response.status_code == 503 else ServiceError
    return cls(response.status_code, code, message, field)


def _retry_after(response: httpx.Response, default: float) -> float:
    """Seconds the server asked us to wait; our own backoff for an HTTP date."""
    value = response.headers.get("retry-after", "")
    try:
        return max(0.0, float(value))
    except ValueError:
        return default


# ------------------------------------------------------------------ the client
class Client:
    """Typed calls to every endpoint; thread-safe (one httpx connection pool)."""

    def __init__(self, base_url: str, *, api_key: str | None = None,
                 timeout: float = DEFAULT_TIMEOUT, retry_deadline: float = DEFAULT_RETRY_DEADLINE,
                 transport: httpx.BaseTransport | None = None) -> None:
        if api_key and not (api_key.isascii() and api_key.isprintable()
                            and not any(c.isspace() for c in api_key)):
            raise InvalidRequest("api_key must be printable ASCII without spaces (as the "
                                 "server's API_KEY is): a header carries bytes", "api_key")
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.timeout = timeout
        self.retry_deadline = retry_deadline
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers,
                                  timeout=timeout, transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def request(self, method: str, path: str, *, json: Json | None = None,
                params: Json | None = None, timeout: float | None = None,
                retry_deadline: float | None = None) -> httpx.Response:
        """One call, retried on 503 and on refused connections until the retry deadline."""
        give_up = time.monotonic() + (self.retry_deadline if retry_deadline is None
                                      else retry_deadline)
        content = _encode(json)
        headers = {"Content-Type": "application/json"} if content is not None else None
        backoff = 0.1
        while True:
            try:
                response = self._http.request(method, path, content=content, headers=headers,
                                              params=params,
                                              timeout=self.timeout if timeout is None else timeout)
            except (httpx.ConnectError, httpx.ConnectTimeout) as exc:
                # nothing was sent: always safe to retry
                if time.monotonic() + backoff > give_up:
                    raise ServiceUnreachable(0, "unreachable", str(exc) or type(exc).__name__
                                             ) from exc
                time.sleep(backoff)
                backoff = min(2 * backoff, MAX_RETRY_SLEEP)
                continue
            except httpx.TimeoutException as exc:  # sent, unanswered: not ours to repeat
                limit = self.timeout if timeout is None else timeout
                raise ServiceTimeout(0, "timeout", f"no answer to {method} {path} within "
                                     f"{limit:g} s ({type(exc).__name__})") from exc
            except httpx.TransportError as exc:
                raise ServiceError(0, "transport_error", f"{method} {path}: "
                                   f"{str(exc) or type(exc).__name__}") from exc
            except UnicodeEncodeError as exc:  # a header or URL httpx cannot write
                raise InvalidRequest(f"the request cannot be sent: {exc}") from None
            if response.is_success:
                return response
            # Only a 503 with Retry-After is transient (busy, starting); one without it
            # (e.g. rendering unavailable) will not change by waiting.
            if response.status_code == 503 and "retry-after" in response.headers:
                wait = min(_retry_after(response, backoff), MAX_RETRY_SLEEP)
                if time.monotonic() + wait <= give_up:
                    time.sleep(wait)
                    backoff = min(2 * backoff, MAX_RETRY_SLEEP)
                    continue
            raise _error(response)

    def _json(self, method: str, path: str, body: Json | None = None,
              timeout: float | None = None, **kw: Any) -> Any:
        response = self.request(method, path, json=body, timeout=timeout, **kw)
        try:
            return response.json()
        except ValueError:  # a 2xx that is not JSON: a proxy's page, not this service
            raise ServiceError(response.status_code, "invalid_response",
                               f"{method} {path} answered {response.status_code} without JSON: "
                               f"{response.text[:200]!r}") from None

    # -------------------------------------------------------------- endpoints
    def healthz(self, timeout: float | None = None) -> Json:
        return self._json("GET", "/healthz", timeout=timeout)

    def readyz(self, timeout: float | None = None) -> Json:
        """Raises ``ServiceUnavailable`` when the server stays unready past the retry deadline."""
        return self._json("GET", "/readyz", timeout=timeout)

    def models(self, timeout: float | None = None) -> list[ModelInfo]:
        return self._json("GET", "/models", timeout=timeout)["models"]

    def metrics(self, timeout: float | None = None) -> str:
        return self.request("GET", "/metrics", timeout=timeout).text

    def decompose(self, target: RotationLike, initial: RotationLike | None = None, *,
                  sequence: str = "zxz", axes: Sequence[Any] | None = None,
                  split_large: bool = False, timeout: float | None = None) -> DecomposeResult:
        body: Json = {"target": _rotation(target), "split_large": split_large}
        if initial is not None:
            body["initial"] = _rotation(initial)
        if axes is not None:
            body["axes"] = _plain(list(axes))
        else:
            body["sequence"] = sequence
        return self._json("POST", "/decompose", body, timeout)

    def act(self, model: str, observation: Any, desired_goal: Any,
            timeout: float | None = None) -> ActResult:
        body = {"model": model, "observation": _plain(observation),
                "desired_goal": _plain(desired_goal)}
        return self._json("POST", "/act", body, timeout)

    def episode(self, target: RotationLike | None = None, *, rotation: RotationLike | None = None,
                initial: RotationLike | None = None, sequence: str | None = None,
                axes: Sequence[Any] | None = None, policy: str = "chained",
                mode: Literal["open_loop", "converge"] | None = None,
                split_large: bool = False, steps_per_stage: int = 100, budget: int | None = None,
                seed: int = 0, record: Literal["summary", "trajectory", "full"] = "trajectory",
                tilted_stages: str | None = None, perturbation: Mapping[str, Any] | None = None,
                rules: Mapping[str, Any] | None = None, timeout: float | None = None
                ) -> EpisodeResult:
        """``POST /episode``; a field left ``None`` (``sequence``, ``mode``, ``budget``,
        ``tilted_stages``, ``perturbation``, ``rules``) takes the server's default, so the
        client never disagrees with the server it talks to. ``perturbation`` stress-tests
        the controller (e.g. ``{"delay_steps": 1}``: 40 ms of action latency); ``rules``
        overrides the chain's policy where no table decides (the server's ``/models`` and
        docs/robustness.md, docs/chain.md name the fields)."""
        body = episode_body(target=target, rotation=rotation, initial=initial,
                            sequence=sequence, axes=axes, policy=policy, mode=mode,
                            split_large=split_large, steps_per_stage=steps_per_stage,
                            budget=budget, seed=seed, record=record,
                            tilted_stages=tilted_stages,
                            perturbation=None if perturbation is None else dict(perturbation),
                            rules=None if rules is None else dict(rules))
        return self.post_episode(body, timeout)

    def post_episode(self, body: Json, timeout: float | None = None) -> EpisodeResult:
        """``POST /episode`` with a ready body (see ``episode_body``)."""
        return self._json("POST", "/episode", body, timeout)

    def episode_video(self, body: Json, *, size: int | None = None,
                      max_frames: int | None = None, timeout: float | None = None) -> bytes:
        """The rendered rollout of ``body`` (as for ``post_episode``) as GIF bytes.

        ``size`` and ``max_frames`` default to the server's (240 px, 100 frames, or its caps).
        """
        params = {k: v for k, v in (("size", size), ("max_frames", max_frames)) if v is not None}
        return self.request("POST", "/episode/video", json=body, params=params,
                            timeout=timeout).content


def episode_body(*, target: RotationLike | None = None, rotation: RotationLike | None = None,
                 initial: RotationLike | None = None, sequence: str | None = None,
                 axes: Sequence[Any] | None = None, **fields: Any) -> Json:
    """The JSON body of ``/episode``; rotations may be objects or bare quaternions, and a
    field left ``None`` is left out (the server's default)."""
    body: Json = {} if sequence is None else {"sequence": sequence}
    for name, value in (("target", target), ("rotation", rotation), ("initial", initial)):
        if value is not None:
            body[name] = _rotation(value)
    if axes is not None:
        body["axes"] = _plain(list(axes))
    body.update({k: v for k, v in fields.items() if v is not None})
    return body


__all__ = [
    "DEFAULT_RETRY_DEADLINE", "DEFAULT_TIMEOUT", "ActResult", "Client", "DecomposeResult",
    "EpisodeResult", "InvalidRequest", "Json", "ModelInfo", "RotationLike", "ServiceError",
    "ServiceTimeout", "ServiceUnavailable", "ServiceUnreachable", "StageResult", "episode_body",
    "euler", "matrix", "quaternion", "rotvec",
]
