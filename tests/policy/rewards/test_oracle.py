"""Oracles: the HTTP chat-completions client over a loopback server, and the local critic."""

from __future__ import annotations

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from pandora_policy.rewards.oracle import (
    HttpOracle,
    LocalCritic,
    OracleError,
    make_oracle,
    parse_reply,
)
from pandora_policy.rewards.summary import summarize_hand

DT = 0.05
GOOD = {"s_coh": 0.8, "s_sty": 0.6, "rationale": "steady"}


class ChatServer:
    """A loopback chat-completions endpoint that plays a script of replies, then GOOD forever.

    Script items: "malformed" (200 with non-JSON content), ("status", code, retry_after),
    ("sleep", seconds) (answers GOOD, late), "ok".
    """

    def __init__(self, script):
        self.script = list(script)
        self.requests: list[dict] = []
        self.lock = threading.Lock()
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep pytest output clean
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                with outer.lock:
                    outer.requests.append({"path": self.path, "body": body,
                                           "auth": self.headers.get("Authorization")})
                    step = outer.script.pop(0) if outer.script else "ok"
                if isinstance(step, tuple) and step[0] == "status":
                    self.send_response(step[1])
                    if step[2] is not None:
                        self.send_header("Retry-After", str(step[2]))
                    self.send_header("Content-Length", "2")
                    self.end_headers()
                    self.wfile.write(b"{}")
                    return
                if isinstance(step, tuple) and step[0] == "sleep":
                    time.sleep(step[1])
                content = "this is not json {" if step == "malformed" else json.dumps(GOOD)
                payload = json.dumps({
                    "id": "x", "object": "chat.completion", "model": body["model"],
                    "choices": [{"index": 0, "finish_reason": "stop",
                                 "message": {"role": "assistant", "content": content}}],
                }).encode()
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    self.end_headers()
                    self.wfile.write(payload)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the client gave up (timeout test)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def _roll(onsets, key=30, length=2, steps=60):
    r = np.zeros((steps, 88), dtype=bool)
    for t in onsets:
        r[t : t + length, key] = True
    return r


def _summary(hand="left", onsets=(0, 8, 16, 24, 32, 40), played=None):
    target = _roll(onsets)
    return summarize_hand(hand, target, _roll(played or onsets), DT, "song", "waltz")


def _oracle(url, tmp_path, **kw):
    kw.setdefault("backoff_s", 0.01)
    return HttpOracle(url, "test-model", api_key="sk-test", cache_dir=tmp_path / "cache", **kw)


def test_request_shape_and_cache_hit_makes_no_second_request(tmp_path):
    with ChatServer([]) as srv:
        orc = _oracle(srv.url, tmp_path)
        s = _summary()
        first = orc.score(s)
        assert (first.s_coh, first.s_sty, first.rationale) == (0.8, 0.6, "steady")
        assert len(srv.requests) == 1
        req = srv.requests[0]
        assert req["path"] == "/v1/chat/completions"
        assert req["auth"] == "Bearer sk-test"
        assert req["body"]["model"] == "test-model"
        assert req["body"]["response_format"]["type"] == "json_schema"
        assert json.loads(req["body"]["messages"][1]["content"])["hand"] == "left"
        # A fresh client (a repeated evaluation) reads the disk cache: no second request.
        again = _oracle(srv.url, tmp_path).score(_summary())
        assert again == first
        assert len(srv.requests) == 1
        # A different summary is a different prompt: one more request.
        orc.score(_summary(played=(0, 9, 16, 24, 32, 40)))
        assert len(srv.requests) == 2
        assert orc.name == "http:test-model"


def test_malformed_then_valid(tmp_path):
    with ChatServer(["malformed"]) as srv:
        sc = _oracle(srv.url, tmp_path).score(_summary())
        assert sc.s_coh == 0.8 and len(srv.requests) == 2


def test_malformed_forever_is_a_clear_error(tmp_path):
    with ChatServer(["malformed"] * 10) as srv:
        with pytest.raises(OracleError, match="malformed reply.*3 attempts|3 attempts.*malformed"):
            _oracle(srv.url, tmp_path, max_retries=2).score(_summary())
        assert len(srv.requests) == 3


def test_429_then_success_honours_retry_after(tmp_path):
    with ChatServer([("status", 429, 1)]) as srv:
        t0 = time.monotonic()
        sc = _oracle(srv.url, tmp_path).score(_summary())
        waited = time.monotonic() - t0
        assert sc.s_sty == 0.6 and len(srv.requests) == 2
        assert waited >= 0.9  # Retry-After: 1 beats the 0.01 s backoff


def test_5xx_retried_4xx_not(tmp_path):
    with ChatServer([("status", 503, None), ("status", 502, None)]) as srv:
        assert _oracle(srv.url, tmp_path).score(_summary()).s_coh == 0.8
        assert len(srv.requests) == 3
    with ChatServer([("status", 401, None)]) as srv:
        with pytest.raises(OracleError, match="HTTP 401"):
            _oracle(srv.url, tmp_path / "fresh").score(_summary())
        assert len(srv.requests) == 1


def test_timeout_then_success_and_timeout_forever(tmp_path):
    with ChatServer([("sleep", 1.0)]) as srv:
        sc = _oracle(srv.url, tmp_path, timeout_s=0.3).score(_summary())
        assert sc.s_coh == 0.8 and len(srv.requests) == 2
    with ChatServer([("sleep", 1.0)] * 5) as srv:
        with pytest.raises(OracleError, match="timed out"):
            _oracle(srv.url, tmp_path / "b", timeout_s=0.2, max_retries=1).score(_summary())


def test_concurrency_cap_and_batch_order(tmp_path):
    with ChatServer([("sleep", 0.3)] * 6) as srv:
        orc = _oracle(srv.url, tmp_path, max_concurrency=3)
        summaries = [_summary(played=(0, 8, 16, 24, 32, 40 + k)) for k in range(6)]
        t0 = time.monotonic()
        out = orc.score_many(summaries)
        elapsed = time.monotonic() - t0
        assert len(out) == 6 and len(srv.requests) == 6
        assert 0.55 <= elapsed < 1.5  # 6 requests of 0.3 s, 3 at a time: ~0.6 s, not 1.8 s


def test_connection_refused_is_clear(tmp_path):
    orc = HttpOracle("http://127.0.0.1:9/v1", "m", cache_dir=tmp_path, max_retries=1,
                     backoff_s=0.01, timeout_s=1.0)
    with pytest.raises(OracleError, match="connection failed"):
        orc.score(_summary())


def test_missing_env_is_clear(monkeypatch):
    monkeypatch.delenv("PANDORA_LLM_BASE_URL", raising=False)
    with pytest.raises(OracleError, match="PANDORA_LLM_BASE_URL"):
        make_oracle("http")
    assert make_oracle("none") is None
    assert make_oracle("local").name == "local"


def test_parse_reply_validation():
    assert parse_reply(json.dumps(GOOD)).s_coh == 0.8
    for bad in ['{"s_coh": 1.5, "s_sty": 0.1, "rationale": "x"}', '{"s_coh": 0.5}', "[1]",
                '{"s_coh": true, "s_sty": 0.1, "rationale": "x"}']:
        with pytest.raises(ValueError):
            parse_reply(bad)


def test_local_critic_ranks_steady_left_hand_above_jittery():
    onsets = (0, 8, 16, 24, 32, 40, 48)
    jittery = (0, 10, 15, 26, 31, 42, 47)
    steady = LocalCritic().score(_summary("left", onsets, onsets))
    shaky = LocalCritic().score(_summary("left", onsets, jittery))
    assert steady.s_coh > shaky.s_coh
    assert steady.s_coh == pytest.approx(1.0)
    assert "left hand" in shaky.rationale and "jitter" in shaky.rationale
    # Deterministic, and a silent hand scores zero.
    assert LocalCritic().score(_summary("left", onsets, jittery)) == shaky
    silent = summarize_hand("left", _roll(onsets), np.zeros((60, 88), bool), DT)
    assert LocalCritic().score(silent).s_coh == 0.0


def test_local_critic_right_hand_style_follows_articulation():
    onsets = (0, 8, 16, 24, 32, 40)
    target = _roll(onsets, length=4)
    legato = summarize_hand("right", target, _roll(onsets, length=4), DT)
    staccato = summarize_hand("right", target, _roll(onsets, length=1), DT)
    assert staccato.duration_ratio == pytest.approx(0.25)
    assert LocalCritic().score(legato).s_sty > LocalCritic().score(staccato).s_sty


def test_silent_server_meets_the_total_deadline(tmp_path):
    """A server that accepts and never answers costs the deadline, not retries x timeout."""
    import socket

    lsock = socket.socket()
    lsock.bind(("127.0.0.1", 0))
    lsock.listen(8)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        lsock.settimeout(0.1)
        while not stop.is_set():
            try:
                held.append(lsock.accept()[0])  # read nothing, answer nothing
            except OSError:
                continue

    th = threading.Thread(target=accept, daemon=True)
    th.start()
    try:
        url = f"http://127.0.0.1:{lsock.getsockname()[1]}/v1"
        orc = _oracle(url, tmp_path, timeout_s=30.0, max_retries=3, deadline_s=0.8)
        t0 = time.monotonic()
        with pytest.raises(OracleError, match=r"total deadline of 0.8 s"):
            orc.score(_summary())
        assert time.monotonic() - t0 < 2.0
    finally:
        stop.set()
        th.join()
        for c in held:
            c.close()
        lsock.close()


def test_deadline_from_env_and_bad_values(monkeypatch):
    monkeypatch.setenv("PANDORA_LLM_BASE_URL", "http://127.0.0.1:9/v1")
    monkeypatch.setenv("PANDORA_LLM_MODEL", "m")
    monkeypatch.setenv("PANDORA_LLM_DEADLINE_S", "7.5")
    assert make_oracle("http").deadline_s == 7.5
    monkeypatch.setenv("PANDORA_LLM_DEADLINE_S", "soon")
    with pytest.raises(OracleError, match="PANDORA_LLM_DEADLINE_S"):
        make_oracle("http")
    with pytest.raises(OracleError, match="deadline_s"):
        HttpOracle("http://127.0.0.1:9/v1", "m", deadline_s=float("nan"))
