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

__all__ = ["load_test", "fleet_test"]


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


def fleet_test(
    uri: str,
    policy,
    robots: int = 16,
    duration: float = 20.0,
    *,
    control_rate: float = 30.0,
    every: int | None = 4,
    delay: int = 2,
    execution_horizon: int = 4,
    token: str | None = None,
    warmup: float = 1.0,
) -> dict[str, Any]:
    """``robots`` robots on one server, each its own connection (all on one asyncio loop, so the
    clients cost this process little), each sending a streaming FASTER request (HAS, ``delay``
    rows of prefix, early stop at ``execution_horizon``) every ``every`` control ticks at
    ``control_rate`` Hz, the robots' phases spread over one such period; ``every=None``: back to
    back, the next request the moment the last one's final frame is in.

    Each request's time to first action is measured at the client (the request sent to its
    first partial frame in). A paced robot stalls when one of its actions arrives after the
    tick that executes it (index i of a request sent at tick k runs at tick k + i), or when a
    request is still open at its next request time. Returns per robot the requests and p50 /
    p90 TTFA, and in all: ``requests``, ``requests_per_s``, ``ttfa_p50_ms`` / ``ttfa_p90_ms``,
    the worst robot's p90 (``ttfa_p90_worst_ms``), ``late_actions``, ``overruns``, ``errors``
    and ``misordered`` (the ``load_test`` check of each reply); the first ``warmup`` s are left out."""
    import asyncio

    from websockets.asyncio.client import connect

    from .protocol import ErrorFrame, FinalFrame, PartialFrame, RequestFrame, decode_server_frame

    cfg = policy.config
    period = 1.0 / control_rate
    prefix = np.zeros((delay, cfg.action_dim), np.float32)
    headers = {"Authorization": f"Bearer {token}"} if token else None

    async def robot(k: int, t_start: float, stats: dict) -> None:
        obs = dict(policy.example_observation(k), time=0.0)
        try:
            ws = await connect(uri, additional_headers=headers, max_size=None, compression=None)
        except Exception:  # noqa: BLE001 - counted
            stats["errors"] += 1
            return
        try:
            if not isinstance(await ws.recv(), bytes):  # the metadata frame (any protocol version)
                stats["errors"] += 1
                return
            phase = 0.0 if every is None else (k / robots) * every * period
            n = 0
            t_end = t_start + duration
            while True:
                t_send = t_start + phase + n * (every or 0) * period
                now = time.perf_counter()
                if every is None:
                    t_send = now
                elif t_send < now - 1e-3:  # the last request ran into this one's time
                    stats["overruns"] += 1
                    n += int((now - t_send) // (every * period)) + 1
                    continue
                if t_send >= t_end:
                    break
                if t_send > now:
                    await asyncio.sleep(t_send - now)
                t0 = time.perf_counter()
                frame = RequestFrame.of(
                    obs, n, stream=True, schedule="has", delay=delay, prefix=prefix, horizon=execution_horizon
                )
                await ws.send(frame.encode())
                got, ttfa, late = [], None, 0
                while True:
                    reply = decode_server_frame(await ws.recv())
                    t = time.perf_counter()
                    if isinstance(reply, ErrorFrame):
                        stats["errors"] += 1
                        break
                    if isinstance(reply, PartialFrame):
                        if ttfa is None:
                            ttfa = t - t0
                        for i in reply.indices.tolist():
                            got.append(i)
                            late += every is not None and t > t0 + i * period
                    elif isinstance(reply, FinalFrame):
                        ok = got == sorted(set(got)) and got[:1] == [delay] and reply.valid == len(got)
                        if t0 - t_start >= warmup:
                            stats["ttfa"].append(ttfa)
                            stats["late"] += late
                            stats["misordered"] += not ok
                            stats["done"].append(t)
                        break
                n += 1
        except Exception:  # noqa: BLE001 - counted
            stats["errors"] += 1
        finally:
            await ws.close()

    async def main() -> list[dict]:
        stats = [
            {"ttfa": [], "done": [], "late": 0, "overruns": 0, "errors": 0, "misordered": 0} for _ in range(robots)
        ]
        t_start = time.perf_counter() + 0.5  # every robot connected first
        await asyncio.gather(*(robot(k, t_start, stats[k]) for k in range(robots)))
        return stats

    stats = asyncio.run(main())
    span = max(duration - warmup, 1e-9)
    ttfa = np.concatenate([np.asarray([t for t in s["ttfa"] if t is not None], np.float64) for s in stats]) * 1e3

    def pct(a, q):
        return float(np.percentile(a, q)) if len(a) else None

    per_robot = [
        {
            "requests": len(s["ttfa"]),
            "ttfa_p50_ms": pct(np.asarray(s["ttfa"], np.float64) * 1e3, 50),
            "ttfa_p90_ms": pct(np.asarray(s["ttfa"], np.float64) * 1e3, 90),
        }
        for s in stats
    ]
    worst = [r["ttfa_p90_ms"] for r in per_robot if r["ttfa_p90_ms"] is not None]
    return {
        "robots": robots,
        "every": every,
        "control_rate": control_rate,
        "duration_s": duration,
        "requests": int(sum(len(s["ttfa"]) for s in stats)),
        "requests_per_s": sum(len(s["ttfa"]) for s in stats) / span,
        "ttfa_p50_ms": pct(ttfa, 50),
        "ttfa_p90_ms": pct(ttfa, 90),
        "ttfa_p99_ms": pct(ttfa, 99),
        "ttfa_p90_worst_ms": max(worst) if worst else None,
        "late_actions": int(sum(s["late"] for s in stats)),
        "overruns": int(sum(s["overruns"] for s in stats)),
        "errors": int(sum(s["errors"] for s in stats)),
        "misordered": int(sum(s["misordered"] for s in stats)),
        "per_robot": per_robot,
    }
