"""A bounded load test of a policy server: ``clients`` robots stream at once for ``duration`` s.

Each client (its own thread and connection) sends streaming FASTER requests back to back (HAS,
a prefix of ``delay`` rows, early stop at ``execution_horizon``) and checks every reply: the
partial frames carry strictly increasing indices from ``delay`` on, covering
``[delay, delay + s)``, and the final frame's ``valid`` equals the actions received (each frame
decoded and checked by :func:`~faster.serving.protocol.decode_server_frame`; a malformed one
counts as an error). It reports requests served, actions delivered and the per-action delivery
latency (the server's ``finalized_at`` to the arrival in the client, over loopback).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from .ws_client import PolicyClient

__all__ = ["load_test"]


def load_test(
    uri: str,
    policy,
    clients: int = 8,
    duration: float = 30.0,
    delay: int = 2,
    execution_horizon: int = 4,
    token: str | None = None,
) -> dict[str, Any]:
    """Runs the load test (see the module) and returns its report: requests, actions,
    misordered, errors, latency p50 / p99 / max in ms."""
    cfg = policy.config
    prefix = np.zeros((delay, cfg.action_dim), np.float32)
    stats = [{"requests": 0, "actions": 0, "misordered": 0, "errors": 0, "latency": []} for _ in range(clients)]
    start = threading.Barrier(clients + 1)

    def run(k: int) -> None:
        st = stats[k]
        try:
            client = PolicyClient(uri, token=token)
        except Exception:  # noqa: BLE001 - counted
            st["errors"] += 1
            start.wait()
            return
        start.wait()
        obs = dict(policy.example_observation(k), time=0.0)
        deadline = time.monotonic() + duration
        try:
            while time.monotonic() < deadline:
                got = []
                for index, _action, finalized in client.stream(
                    obs, schedule="has", delay=delay, prefix=prefix, horizon=execution_horizon
                ):
                    got.append(index)
                    st["latency"].append(time.time() - finalized)
                ok = (
                    got == sorted(set(got))
                    and got[:1] == [delay]
                    and set(range(delay, delay + execution_horizon)) <= set(got)
                    and client.last_final is not None
                    and client.last_final.valid == len(got)
                )
                st["misordered"] += not ok
                st["requests"] += 1
                st["actions"] += len(got)
        except Exception:  # noqa: BLE001 - counted
            st["errors"] += 1
        finally:
            client.close()

    threads = [threading.Thread(target=run, args=(k,), daemon=True) for k in range(clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.monotonic()
    for t in threads:
        t.join(duration + 60)
    elapsed = time.monotonic() - t0
    lat = np.concatenate([np.asarray(s["latency"], np.float64) for s in stats]) if clients else np.zeros(0)
    return {
        "clients": clients,
        "duration_s": elapsed,
        "requests": int(sum(s["requests"] for s in stats)),
        "requests_per_client": [s["requests"] for s in stats],
        "actions": int(sum(s["actions"] for s in stats)),
        "misordered": int(sum(s["misordered"] for s in stats)),
        "errors": int(sum(s["errors"] for s in stats)),
        "latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else None,
        "latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else None,
        "latency_max_ms": float(lat.max() * 1e3) if lat.size else None,
    }
