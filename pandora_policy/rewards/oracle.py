"""The per-hand performance oracle: S_coh (coherence) and S_sty (style) in [0, 1] with a rationale.

Two implementations behind one interface (:class:`Oracle`):

* :class:`LocalCritic` (the default, offline, deterministic) computes both scores from the
  :class:`~pandora_policy.rewards.summary.HandSummary` alone;
* :class:`HttpOracle` asks an OpenAI-compatible chat-completions endpoint (``PANDORA_LLM_BASE_URL``,
  ``PANDORA_LLM_MODEL``, ``PANDORA_LLM_API_KEY``) for a JSON-schema-constrained reply, validates
  it, retries malformed replies, timeouts, 429 and 5xx with exponential backoff (honouring
  ``Retry-After``), caps concurrent requests, and caches replies on disk keyed by the prompt's
  SHA-256 so a repeated evaluation makes no request.

Local critic, per hand, from the summary's counts and timings (all factors in [0, 1]):

    notes    = (n_matched / n_target) * (1 - extra / n_played)        (1 when there is nothing)
    rhythm   = exp(-(ioi_jitter_ms / 60)^2)                           (1 with too few onsets)
    timing   = exp(-(onset_dev_mean_ms^2 + onset_dev_std_ms^2) / 80^2)
    artic    = exp(-(ln duration_ratio / 0.5)^2)                      (1 with no match)
    dynamics = exp(-(ln dynamics_ratio / 0.7)^2)                      (1 when unknown)

    left  (accompaniment, judged on steadiness):
        S_coh = notes * (0.7 rhythm + 0.3 timing)
        S_sty = sqrt(notes) * (0.5 artic + 0.5 dynamics)
    right (melody, judged on expression):
        S_coh = notes * (0.5 rhythm + 0.5 timing)
        S_sty = sqrt(notes) * (0.4 dynamics + 0.3 artic + 0.3 timing)
"""

from __future__ import annotations

import abc
import email.utils
import hashlib
import json
import math
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from pandora_data.errors import PandoraError
from pandora_data.workdir import write_json
from pandora_policy.rewards.summary import HandSummary

ENV_BASE_URL = "PANDORA_LLM_BASE_URL"
ENV_MODEL = "PANDORA_LLM_MODEL"
ENV_API_KEY = "PANDORA_LLM_API_KEY"
ENV_CACHE = "PANDORA_LLM_CACHE"
ENV_DEADLINE = "PANDORA_LLM_DEADLINE_S"
_DEFAULT_CACHE = Path.home() / ".cache" / "pandora" / "llm"
_DEFAULT_TIMEOUT_S = 30.0
_DEFAULT_RETRIES = 3  # attempts after the first
# Total time one score may take across all attempts and waits (s): a server that accepts and
# never answers must not cost retries x timeout.
_DEFAULT_DEADLINE_S = 45.0
_MIN_ATTEMPT_S = 0.05  # an attempt with less time than this left is not started
_DEFAULT_BACKOFF_S = 0.5  # first retry delay; doubles each retry
_MAX_BACKOFF_S = 30.0  # cap on any wait, Retry-After included
_DEFAULT_CONCURRENCY = 4
_RATIONALE_MAX = 400  # characters kept of a rationale
_RETRY_STATUS = frozenset({429, 500, 502, 503, 504})
_BODY_EXCERPT = 200

# Local critic scales (see the module docstring).
_JITTER_SCALE_MS = 60.0
_TIMING_SCALE_MS = 80.0
_ARTIC_SCALE = 0.5  # in ln(duration ratio): x1.65 or /1.65 -> exp(-1)
_DYN_SCALE = 0.7  # in ln(speed ratio): x2 or /2 -> exp(-1)

SCORE_SCHEMA = {
    "type": "object",
    "properties": {
        "s_coh": {"type": "number", "minimum": 0, "maximum": 1},
        "s_sty": {"type": "number", "minimum": 0, "maximum": 1},
        "rationale": {"type": "string"},
    },
    "required": ["s_coh", "s_sty", "rationale"],
    "additionalProperties": False,
}

SYSTEM_PROMPT = (
    "You are a strict piano teacher judging one hand of a robot's piano performance against the "
    "score. You receive a JSON summary: note counts (target, played, matched, missed, extra), "
    "onset deviations and inter-onset-interval jitter in milliseconds, tempo ratio, articulation "
    "(performed/target duration ratio), dynamics (robot/human press-speed ratio) and the piece's "
    "style hints. Rate coherence s_coh (correct notes, steady rhythm; for the left hand above all "
    "a stable accompaniment) and style s_sty (dynamics, articulation and timing that fit the "
    "piece; for the right hand above all an expressive melody), each in [0, 1], and give a "
    "rationale of at most two sentences. Reply with JSON only."
)


class OracleError(PandoraError):
    """The oracle could not produce a valid score (network, server or reply problem)."""


@dataclass(frozen=True)
class OracleScore:
    """An oracle's judgment of one hand.

    Attributes:
        s_coh: coherence in [0, 1].
        s_sty: style in [0, 1].
        rationale: short explanation.
    """

    s_coh: float
    s_sty: float
    rationale: str

    def to_dict(self) -> dict:
        return {"s_coh": self.s_coh, "s_sty": self.s_sty, "rationale": self.rationale}


class Oracle(abc.ABC):
    """Scores a hand's performance summary."""

    @property
    @abc.abstractmethod
    def name(self) -> str:
        """Short name for reports, e.g. "local" or "http:<model>"."""

    @abc.abstractmethod
    def score(self, summary: HandSummary) -> OracleScore:
        """S_coh, S_sty and a rationale for one hand."""

    def score_many(self, summaries: list[HandSummary]) -> list[OracleScore]:
        """Score several summaries (in order); implementations may do it concurrently."""
        return [self.score(s) for s in summaries]


# --------------------------------------------------------------------------------- local critic


def _gauss(x: float, scale: float) -> float:
    return math.exp(-((x / scale) ** 2))


class LocalCritic(Oracle):
    """Deterministic offline critic (formulas in the module docstring)."""

    @property
    def name(self) -> str:
        return "local"

    def score(self, summary: HandSummary) -> OracleScore:
        s = summary
        hit = s.n_matched / s.n_target if s.n_target else 1.0
        clean = 1.0 - s.extra / s.n_played if s.n_played else 1.0
        notes = hit * clean
        rhythm = _gauss(s.ioi_jitter_ms, _JITTER_SCALE_MS) if s.ioi_jitter_ms is not None else 1.0
        timing = math.exp(
            -(s.onset_dev_mean_ms**2 + s.onset_dev_std_ms**2) / _TIMING_SCALE_MS**2
        )
        artic = (_gauss(math.log(s.duration_ratio), _ARTIC_SCALE)
                 if s.duration_ratio and s.duration_ratio > 0 else 1.0)
        dyn = (_gauss(math.log(s.dynamics_ratio), _DYN_SCALE)
               if s.dynamics_ratio and s.dynamics_ratio > 0 else 1.0)
        if s.hand == "left":
            s_coh = notes * (0.7 * rhythm + 0.3 * timing)
            s_sty = math.sqrt(notes) * (0.5 * artic + 0.5 * dyn)
        else:
            s_coh = notes * (0.5 * rhythm + 0.5 * timing)
            s_sty = math.sqrt(notes) * (0.4 * dyn + 0.3 * artic + 0.3 * timing)
        jit = f"{s.ioi_jitter_ms:.0f} ms" if s.ioi_jitter_ms is not None else "n/a"
        rationale = (
            f"{s.hand} hand: {s.n_matched}/{s.n_target} notes, {s.extra} extra; IOI jitter {jit}, "
            f"onsets {s.onset_dev_mean_ms:+.0f}±{s.onset_dev_std_ms:.0f} ms; "
            f"rhythm {rhythm:.2f}, timing {timing:.2f}, articulation {artic:.2f}, "
            f"dynamics {dyn:.2f}."
        )
        return OracleScore(_clip01(s_coh), _clip01(s_sty), rationale)


def _clip01(x: float) -> float:
    return float(min(1.0, max(0.0, x)))


# ---------------------------------------------------------------------------------- HTTP oracle


def _retry_after_s(value: str | None) -> float | None:
    """Seconds to wait from a Retry-After header (delta-seconds or HTTP-date), or None."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def parse_reply(content: str) -> OracleScore:
    """Validate a reply's message content against :data:`SCORE_SCHEMA`.

    Raises:
        ValueError: the content is not a JSON object with s_coh, s_sty in [0, 1] and a rationale.
    """
    try:
        obj = json.loads(content)
    except (TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"reply is not JSON ({err})") from None
    if not isinstance(obj, dict):
        raise ValueError("reply is not a JSON object")
    vals = {}
    for k in ("s_coh", "s_sty"):
        v = obj.get(k)
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise ValueError(f"reply field {k!r} = {v!r} is not a number in [0, 1]")
        vals[k] = float(v)
    rationale = obj.get("rationale")
    if not isinstance(rationale, str):
        raise ValueError("reply field 'rationale' is missing or not a string")
    return OracleScore(vals["s_coh"], vals["s_sty"], rationale.strip()[:_RATIONALE_MAX])


class HttpOracle(Oracle):
    """OpenAI-compatible chat-completions oracle with retries, a concurrency cap and a disk cache.

    Args:
        base_url: API root, e.g. "https://api.openai.com/v1" (``/chat/completions`` is appended).
        model: model name.
        api_key: bearer token (None: no Authorization header, for local servers).
        cache_dir: reply cache folder (None: ``$PANDORA_LLM_CACHE`` or ~/.cache/pandora/llm).
        timeout_s: per-request timeout (s).
        max_retries: retries after the first attempt (timeouts, 429, 5xx, malformed replies).
        backoff_s: first retry delay (s), doubled per retry, capped at ``max_backoff_s``.
        max_backoff_s: cap on any wait (s), Retry-After included.
        max_concurrency: requests in flight at once (threads share one semaphore).
        temperature: sampling temperature (0 for repeatable judgments).
        deadline_s: total time (s) one score may take, all attempts and waits together; each
            attempt's timeout is cut to what is left.
    """

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None = None,
        cache_dir: Path | str | None = None,
        timeout_s: float = _DEFAULT_TIMEOUT_S,
        max_retries: int = _DEFAULT_RETRIES,
        backoff_s: float = _DEFAULT_BACKOFF_S,
        max_backoff_s: float = _MAX_BACKOFF_S,
        max_concurrency: int = _DEFAULT_CONCURRENCY,
        temperature: float = 0.0,
        deadline_s: float = _DEFAULT_DEADLINE_S,
    ):
        import httpx

        if not base_url:
            raise OracleError(f"HTTP oracle needs a base URL: set {ENV_BASE_URL}")
        if not model:
            raise OracleError(f"HTTP oracle needs a model name: set {ENV_MODEL}")
        self.base_url = base_url.rstrip("/")
        self.model = model
        self.api_key = api_key
        default_cache = os.environ.get(ENV_CACHE) or _DEFAULT_CACHE
        self.cache_dir = Path(cache_dir) if cache_dir is not None else Path(default_cache)
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.max_concurrency = max(1, max_concurrency)
        self.temperature = temperature
        if not deadline_s > 0:  # also rejects NaN
            raise OracleError(f"HTTP oracle deadline_s={deadline_s!r}: give a positive time (s)")
        self.deadline_s = float(deadline_s)
        self._sem = threading.Semaphore(self.max_concurrency)
        self._lock = threading.Lock()
        self.requests = 0  # HTTP requests sent (all attempts)
        self.cache_hits = 0
        self._client = httpx.Client(timeout=httpx.Timeout(timeout_s))

    @classmethod
    def from_env(cls, **kwargs) -> HttpOracle:
        """Build from ``PANDORA_LLM_BASE_URL`` / ``_MODEL`` / ``_API_KEY`` / ``_DEADLINE_S``
        (kwargs override)."""
        kwargs.setdefault("base_url", os.environ.get(ENV_BASE_URL, ""))
        if os.environ.get(ENV_DEADLINE):
            try:
                kwargs.setdefault("deadline_s", float(os.environ[ENV_DEADLINE]))
            except ValueError:
                raise OracleError(f"{ENV_DEADLINE}={os.environ[ENV_DEADLINE]!r}: give a number "
                                  "of seconds") from None
        kwargs.setdefault("model", os.environ.get(ENV_MODEL, ""))
        kwargs.setdefault("api_key", os.environ.get(ENV_API_KEY) or None)
        return cls(**kwargs)

    @property
    def name(self) -> str:
        return f"http:{self.model}"

    def close(self) -> None:
        self._client.close()

    # -- request construction ----------------------------------------------------------------

    def messages(self, summary: HandSummary) -> list[dict]:
        return [
            {"role": "system", "content": SYSTEM_PROMPT},
            {"role": "user", "content": summary.to_text()},
        ]

    def request_body(self, summary: HandSummary) -> dict:
        return {
            "model": self.model,
            "messages": self.messages(summary),
            "temperature": self.temperature,
            "response_format": {
                "type": "json_schema",
                "json_schema": {"name": "hand_score", "strict": True, "schema": SCORE_SCHEMA},
            },
        }

    def cache_key(self, summary: HandSummary) -> str:
        """SHA-256 of the canonical request body (model, prompt, schema, temperature)."""
        body = json.dumps(self.request_body(summary), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(body.encode()).hexdigest()

    def _cache_path(self, key: str) -> Path:
        return self.cache_dir / key[:2] / f"{key}.json"

    # -- scoring -----------------------------------------------------------------------------

    def score(self, summary: HandSummary) -> OracleScore:
        key = self.cache_key(summary)
        path = self._cache_path(key)
        if path.exists():
            try:
                cached = parse_reply(path.read_text())
                with self._lock:
                    self.cache_hits += 1
                return cached
            except (OSError, ValueError):
                pass  # a damaged cache entry is refetched and overwritten
        result = self._request(summary)
        write_json(path, {**result.to_dict(), "model": self.model})
        return result

    def score_many(self, summaries: list[HandSummary]) -> list[OracleScore]:
        """Score concurrently (at most ``max_concurrency`` requests in flight), in order."""
        if len(summaries) <= 1:
            return [self.score(s) for s in summaries]
        with ThreadPoolExecutor(max_workers=self.max_concurrency) as pool:
            return list(pool.map(self.score, summaries))

    def _wait(self, attempt: int, retry_after: float | None, left_s: float) -> None:
        delay = self.backoff_s * (2**attempt)
        if retry_after is not None:
            delay = max(delay, retry_after)
        time.sleep(max(0.0, min(delay, self.max_backoff_s, left_s)))

    def _request(self, summary: HandSummary) -> OracleScore:
        import httpx

        url = f"{self.base_url}/chat/completions"
        headers = {"Content-Type": "application/json"}
        if self.api_key:
            headers["Authorization"] = f"Bearer {self.api_key}"
        body = self.request_body(summary)
        last = "no attempt made"
        end = time.monotonic() + self.deadline_s
        attempts = 0
        for attempt in range(self.max_retries + 1):
            retry_after = None
            try:
                with self._sem:
                    left = end - time.monotonic()
                    if left < _MIN_ATTEMPT_S:
                        break
                    with self._lock:
                        self.requests += 1
                    attempts += 1
                    per_try = min(self.timeout_s, left)
                    resp = self._client.post(url, json=body, headers=headers,
                                             timeout=httpx.Timeout(per_try))
            except httpx.TimeoutException:
                last = f"timed out after {per_try:g} s"
            except httpx.TransportError as err:
                last = f"connection failed ({type(err).__name__}: {err})"
            else:
                if resp.status_code == 200:
                    try:
                        content = resp.json()["choices"][0]["message"]["content"]
                        return parse_reply(content)
                    except (ValueError, KeyError, IndexError, TypeError) as err:
                        last = f"malformed reply ({err})"
                elif resp.status_code in _RETRY_STATUS:
                    last = f"HTTP {resp.status_code}"
                    retry_after = _retry_after_s(resp.headers.get("Retry-After"))
                else:
                    raise OracleError(
                        f"LLM oracle {url} answered HTTP {resp.status_code}: "
                        f"{resp.text[:_BODY_EXCERPT]!r}; check {ENV_BASE_URL}, {ENV_MODEL} and "
                        f"{ENV_API_KEY}"
                    )
            left = end - time.monotonic()
            if attempt < self.max_retries and left >= _MIN_ATTEMPT_S:
                self._wait(attempt, retry_after, left)
        if end - time.monotonic() < _MIN_ATTEMPT_S:
            raise OracleError(
                f"LLM oracle {url} (model {self.model}) gave no score within its total deadline "
                f"of {self.deadline_s:g} s ({attempts} attempt(s), last: {last}); check the "
                "server or use --oracle local"
            )
        raise OracleError(
            f"LLM oracle {url} (model {self.model}) failed after {attempts} attempts: "
            f"{last}; check the server or use --oracle local"
        )


# ------------------------------------------------------------------------------------- factory

ORACLE_KINDS = ("none", "local", "http")


def make_oracle(kind: str = "local", **http_kwargs) -> Oracle | None:
    """The oracle for an ``--oracle`` setting: "none" (no LLM term), "local" or "http" (env)."""
    if kind == "none":
        return None
    if kind == "local":
        return LocalCritic()
    if kind == "http":
        return HttpOracle.from_env(**http_kwargs)
    raise PandoraError(f"unknown oracle {kind!r}: use one of {', '.join(ORACLE_KINDS)}")
