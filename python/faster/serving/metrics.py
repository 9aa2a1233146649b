"""The server's Prometheus metrics: ``GET /metrics`` on the server's port.

Each :class:`~faster.serving.server.PolicyServer` has its own registry (two servers in one process
do not share counts). The names, all prefixed ``faster_``:

- ``requests_total``, ``completed_total``, ``cancelled_total``, ``actions_sent_total``,
  ``connections_total``: counters; ``errors_total{code}``: the error frames sent, by
  :class:`~faster.serving.protocol.ErrorCode` (and ``unauthorized`` handshakes);
- ``connections``, ``queue_depth``: gauges (open connections, requests accepted and not yet
  started);
- ``ttfa_seconds`` (the request's start on the model to its first final action, the paper's TTFA
  on the server), ``request_seconds`` (to its last), ``queue_seconds`` (accepted to started):
  histograms per request;
- ``batch_size``: per round of continuous batching, the requests that ran an Euler step in it (those
  of one batched expert pass, plus any that run their own); 1 when the server runs one request at a
  time;
- ``delivery_seconds``: per action, from the moment the server finalized it to the moment its frame
  was handed to the socket (the server's share of the delivery latency; the client's share is
  its receiver's).

:func:`scrape` reads a running server's metrics back (the benches and tests), and
:class:`JsonFormatter` writes the server's log as JSON lines (``faster serve --log-json``).
"""

from __future__ import annotations

import json
import logging

from .._extras import requires

with requires("serve", __name__):
    from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
    from prometheus_client.exposition import CONTENT_TYPE_LATEST
    from prometheus_client.parser import text_string_to_metric_families

__all__ = ["CONTENT_TYPE", "COUNTERS", "JsonFormatter", "ServerMetrics", "scrape"]

CONTENT_TYPE = CONTENT_TYPE_LATEST
# ServerStats' counter names that have a Prometheus counter of their own (the rest are error codes)
COUNTERS = ("connections", "requests", "completed", "cancelled", "actions_sent")

# seconds: from 0.1 ms (delivery) to 10 s (a long queue)
_LATENCY = (1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_BATCH = (1, 2, 4, 8, 16, 32, 64)


class ServerMetrics:
    """One server's metrics; every method is safe from any thread (prometheus_client locks)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self._counters = {
            "connections": Counter("faster_connections", "websocket connections accepted", registry=r),
            "requests": Counter("faster_requests", "inference requests accepted", registry=r),
            "completed": Counter("faster_completed", "requests answered with their final frame", registry=r),
            "cancelled": Counter("faster_cancelled", "requests cancelled before their end", registry=r),
            "actions_sent": Counter("faster_actions_sent", "final actions sent", registry=r),
        }
        self._errors = Counter("faster_errors", "error frames sent, by code", ["code"], registry=r)
        self.open_connections = Gauge("faster_connections_open", "open websocket connections", registry=r)
        self.queue_depth = Gauge("faster_queue_depth", "requests accepted and not yet started", registry=r)
        self.ttfa = Histogram(
            "faster_ttfa_seconds", "request start to its first final action", buckets=_LATENCY, registry=r
        )
        self.request_time = Histogram(
            "faster_request_seconds", "request start to its last action", buckets=_LATENCY, registry=r
        )
        self.queue_time = Histogram("faster_queue_seconds", "request accepted to started", buckets=_LATENCY, registry=r)
        self.batch_size = Histogram("faster_batch_size", "requests per model pass", buckets=_BATCH, registry=r)
        self.delivery = Histogram(
            "faster_delivery_seconds",
            "an action finalized on the server to its frame handed to the socket",
            buckets=_LATENCY,
            registry=r,
        )

    def count(self, name: str, n: int = 1) -> None:
        """A :class:`~faster.serving.server.ServerStats` count: one of :data:`COUNTERS`, or an
        error code."""
        if name in self._counters:
            self._counters[name].inc(n)
        else:
            self._errors.labels(code=name).inc(n)

    def render(self) -> bytes:
        """The Prometheus text exposition of every metric."""
        return generate_latest(self.registry)


def scrape(uri: str, token: str | None = None) -> dict[tuple[str, tuple], float]:
    """``GET /metrics`` of the server at ``uri`` (``ws://host:port`` or ``http://...``), parsed with
    Prometheus' text parser: ``{(sample name, sorted label items): value}``, e.g.
    ``m[("faster_errors_total", (("code", "queue_full"),))]``. ``token``: sent as a bearer token."""
    import urllib.request

    base = uri.replace("ws://", "http://", 1).rstrip("/")
    request = urllib.request.Request(f"{base}/metrics")
    if token is not None:
        request.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(request, timeout=5) as r:
        text = r.read().decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


class JsonFormatter(logging.Formatter):
    """One JSON object per log line (``faster serve --log-json``): ``ts`` (Unix seconds),
    ``level``, ``logger``, ``message``, the record's ``fields`` (the server's events: ``served``,
    ``error``, ``connected``, ``disconnected``, with their request's numbers) and ``exception``
    where there is one."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
            **getattr(record, "fields", {}),
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)
