"""Continuous batching (faster.runtime.batching): rows of one batched pass give each request what it
gets alone, whatever joins or leaves around it; the server on top keeps every client's bound."""

import subprocess
import sys
import threading

import numpy as np
import pytest

from faster.errors import CancelledError, InvalidArgumentError, ShapeError
from faster.runtime.batching import BatchEngine
from faster.runtime.inference import generate

pytest.importorskip("torch")


def _requests(policy):
    """One request of every kind the engine batches or runs alone, each with its own seed."""
    dim = policy.config.action_dim
    rng = np.random.default_rng(0)

    def prefix(rows):
        return (0.1 * rng.standard_normal((rows, dim))).astype(np.float32)

    kinds = [  # (schedule, streamed, delay, prefix rows, horizon)
        ("has", True, 2, 2, 3),  # FASTER: streamed, prefix, early stop
        ("has", False, 1, 1, 4),  # a whole chunk cut at its early stop
        ("constant", False, 0, 0, None),  # sync / async
        ("constant", True, 2, 2, None),  # Training-time RTC, streamed
        ("has", True, 0, 0, None),
        ("rtc-sg", True, 2, 5, 3),  # guided: runs its own steps
        ("rtc", False, 1, 4, 3),  # guided with the VJP: its own steps
        ("pir2", True, 1, 1, 1),  # the staircase's warm call: its own steps
    ]
    return [
        dict(
            observation=dict(policy.example_observation(k), time=0.0),
            request_id=k,
            schedule=schedule,
            streamed=streamed,
            delay=d,
            prefix=prefix(rows) if rows else None,
            horizon=s,
            seed=100 + k,
        )
        for k, (schedule, streamed, d, rows, s) in enumerate(kinds)
    ]


def _alone(policy, request):
    return list(generate(policy, **request))


def _drain(engine, joins=()):
    """Runs rounds until nothing is in flight; ``joins``: (round, key, policy, request) added
    before that round. Returns {key: [Produced]}, {key: error}, {key: largest batch it was in}."""
    produced, errors, batch = {}, {}, {}
    joins = sorted(joins, key=lambda j: j[0])
    rnd = 0
    while len(engine) or joins:
        while joins and joins[0][0] <= rnd:
            _, key, policy, request = joins.pop(0)
            engine.add(key, policy, **request)
        for out in engine.step():
            produced.setdefault(out.key, []).extend(out.produced)
            batch[out.key] = max(batch.get(out.key, 0), out.batch)
            if out.error is not None:
                errors[out.key] = out.error
        rnd += 1
    return produced, errors, batch


def _assert_same(alone, batched, atol=1e-5):
    assert len(batched) == len(alone)
    for a, b in zip(alone, batched, strict=True):
        assert b.step == a.step and b.nfe == a.nfe and b.delivery.done == a.delivery.done
        np.testing.assert_array_equal(b.delivery.indices, a.delivery.indices)
        np.testing.assert_allclose(b.delivery.actions, a.delivery.actions, atol=atol, rtol=1e-5)


@pytest.mark.parametrize("architecture", ["cached", "joint"])
def test_batched_rows_equal_the_requests_alone(tiny_policy, architecture):
    extra = {} if architecture == "cached" else dict(expert_width=64, expert_depth=2, expert_kv_layers=())
    policy = tiny_policy(architecture=architecture, **extra)
    requests = _requests(policy)
    alone = [_alone(policy, r) for r in requests]
    engine = BatchEngine(max_batch=len(requests))
    produced, errors, batch = _drain(engine, [(0, r["request_id"], policy, r) for r in requests])
    assert not errors
    for r, a in zip(requests, alone, strict=True):
        _assert_same(a, produced[r["request_id"]])
    # the plain-velocity rows shared one expert pass; the guided and staircase ones ran their own
    assert [batch[k] for k in range(len(requests))] == [5, 5, 5, 5, 5, 1, 1, 1]


def test_a_request_joining_mid_batch_streams_what_it_streams_alone(tiny):
    requests = _requests(tiny)[:5]
    late = dict(requests[0], request_id=99, seed=7, observation=dict(tiny.example_observation(9), time=0.0))
    alone = _alone(tiny, late)
    # the others start together, the late one joins at round 3, when they are at their fourth step
    produced, errors, batch = _drain(
        BatchEngine(8), [(0, r["request_id"], tiny, r) for r in requests] + [(3, "late", tiny, late)]
    )
    assert not errors and batch["late"] > 1  # it did share the others' expert passes
    _assert_same(alone, produced["late"])
    for r in requests:  # and they are unchanged by its joining
        _assert_same(_alone(tiny, r), produced[r["request_id"]])


def test_a_cancelled_or_failing_row_leaves_and_the_others_are_unchanged(tiny):
    requests = _requests(tiny)[:3]
    cancel = threading.Event()
    bad = dict(requests[0], request_id=50, prefix=np.zeros((3, tiny.config.action_dim + 1), np.float32))
    engine = BatchEngine(8)
    for r in requests:
        engine.add(r["request_id"], tiny, **r)
    engine.add("cancelled", tiny, **dict(requests[0], request_id=60), cancel=cancel)
    engine.add("bad", tiny, **bad)
    first = {o.key: o for o in engine.step()}
    assert first["bad"].done and isinstance(first["bad"].error, ShapeError)  # refused at its join
    assert not first["cancelled"].done
    cancel.set()
    produced, errors, _ = _drain(engine)
    assert isinstance(errors.pop("cancelled"), CancelledError) and not errors
    for r in requests:
        _assert_same(_alone(tiny, r), first[r["request_id"]].produced + produced.get(r["request_id"], []))


def test_each_row_is_handed_out_the_moment_its_step_is_done_before_the_next_rows(tiny):
    """``made`` sees each row's outcome as soon as its Euler step's bookkeeping ends, before the
    next row of the pass is final; ``finalized`` is when it was."""
    import time

    requests = [r for r in _requests(tiny)[:5] if r["streamed"]]
    engine = BatchEngine(8)
    for r in requests:
        engine.add(r["request_id"], tiny, **r)
    handed = 0
    while len(engine):
        seen: list = []  # (outcome, when made saw it)
        t0 = time.perf_counter()
        outcomes = engine.step(made=lambda out, seen=seen: seen.append((out, time.perf_counter())))
        t1 = time.perf_counter()
        assert [o.key for o, _ in seen] == [o.key for o in outcomes if o.produced]  # each once, in order
        for out, called in seen:
            assert t0 < out.finalized <= called <= t1
        for (_, called), (after, _) in zip(seen, seen[1:]):
            assert called < after.finalized  # handed out before the next row was final
        assert all(o.finalized == 0.0 for o in outcomes if not o.produced)
        handed += len(seen)
    assert handed >= 2 * len(requests)  # every row was handed out, most more than once


def test_the_engine_bounds_what_is_in_flight(tiny):
    engine = BatchEngine(max_batch=2)
    r = _requests(tiny)[0]
    engine.add(1, tiny, **r)
    engine.add(2, tiny, **r)
    assert engine.free == 0
    with pytest.raises(InvalidArgumentError, match="full"):
        engine.add(3, tiny, **r)
    with pytest.raises(InvalidArgumentError, match="max_batch"):
        BatchEngine(max_batch=0)


# ----------------------------------------------------------------------------------- the server
def test_the_batched_server_serves_what_one_request_at_a_time_serves(tiny):
    from faster.serving.server import PolicyServer, ServerConfig
    from faster.serving.ws_client import PolicyClient

    requests = [r for r in _requests(tiny) if r["schedule"] != "pir2"]  # pi-R^2 carries per client
    results = {}
    for max_batch in (1, 8):
        with PolicyServer(tiny, ServerConfig(port=0, max_batch=max_batch)) as srv:
            clients = [PolicyClient(srv.uri) for _ in requests]
            got = [None] * len(requests)

            def run(k, r, client, got=got):
                kw = dict(schedule=r["schedule"], delay=r["delay"], prefix=r["prefix"], horizon=r["horizon"])
                if r["streamed"]:
                    got[k] = [a for _, a, _ in client.stream(r["observation"], seed=r["seed"], **kw)]
                else:
                    got[k] = [client.infer(r["observation"], seed=r["seed"], **kw)["actions"]]

            threads = [threading.Thread(target=run, args=(k, r, c)) for k, (r, c) in enumerate(zip(requests, clients))]
            for t in threads:
                t.start()
            for t in threads:
                t.join(60)
            for c in clients:
                c.close()
            results[max_batch] = got
    for k, r in enumerate(requests):
        alone = [p.delivery.actions for p in _alone(tiny, r) if len(p.delivery.indices)]
        for max_batch in (1, 8):
            got = [np.atleast_2d(a) for a in results[max_batch][k]]
            assert len(got) == len(alone), (r["schedule"], max_batch)
            for a, b in zip(alone, got, strict=True):
                np.testing.assert_allclose(b, a, atol=1e-5, rtol=1e-5)


def test_a_flooding_client_gets_queue_full_while_another_is_served_at_once(tiny, wait_until):
    """A connection's requests run one at a time; another connection's joins the batch at the
    next step boundary, whatever the flooder has waiting."""
    from faster.serving.metrics import scrape
    from faster.serving.protocol import packb, unpackb
    from faster.serving.server import PolicyServer, ServerConfig
    from faster.serving.ws_client import PolicyClient, wire_request

    obs = dict(tiny.example_observation(0), time=0.0)
    with PolicyServer(tiny, ServerConfig(port=0, max_queued=4, max_batch=8)) as srv:
        srv.hold(rounds=1)  # the flooder's first request stays in flight until the honest one is in
        flooder, honest = PolicyClient(srv.uri), PolicyClient(srv.uri)
        for rid in range(10):
            flooder._ws.send(packb(wire_request(obs, rid, schedule="constant")))
        wait_until(lambda: srv.stats.errors["queue_full"] == 6, 10, "the flood beyond max_queued to be refused")
        honest._ws.send(packb(wire_request(obs, 0, schedule="constant")))
        wait_until(lambda: srv.stats.requests == 5, 10, "the honest request to be accepted")
        srv.release()
        order = []
        lock = threading.Lock()

        def read(name, client, n):
            for _ in range(n):
                msg = unpackb(client._ws.recv(timeout=30))
                with lock:
                    order.append((name, msg.get("request_id"), "actions" in msg))

        readers = [
            threading.Thread(target=read, args=("flooder", flooder, 10)),
            threading.Thread(target=read, args=("honest", honest, 1)),
        ]
        for t in readers:
            t.start()
        for t in readers:
            t.join(60)
        served = [(name, rid) for name, rid, ok in order if ok]
        assert len(served) == 5 and sum(not ok for *_, ok in order) == 6  # 4 + 1 served, 6 refused
        # the honest request ran beside the flooder's first: it is done before the flooder's second
        flooder_done = [rid for name, rid in served if name == "flooder"]
        assert flooder_done == [0, 1, 2, 3]
        assert served.index(("honest", 0)) <= served.index(("flooder", 1))
        # and shared its expert passes: some held two rows, none more (the flooder has one at a time)
        m = scrape(srv.uri)
        count = m[("faster_batch_size_count", ())]
        assert m[("faster_batch_size_bucket", (("le", "1.0"),))] < count
        assert m[("faster_batch_size_bucket", (("le", "2.0"),))] == count
        flooder.close()
        honest.close()


def test_one_server_serves_several_policies_by_name(tiny, tiny_policy):
    from faster.errors import ProtocolError
    from faster.serving.server import PolicyServer, ServerConfig
    from faster.serving.ws_client import PolicyClient, ServerError

    other = tiny_policy(horizon=12)  # another H: each request is checked against its own policy
    obs = dict(tiny.example_observation(0), time=0.0)
    with PolicyServer({"small": tiny, "long": other}, ServerConfig(port=0)) as srv, PolicyClient(srv.uri) as c:
        meta = c.metadata_frame
        assert list(meta.policies) == ["small", "long"] and meta.model == "small"
        assert meta.policies["long"]["horizon"] == 12 and meta.horizon == tiny.config.horizon
        for name, policy in (("small", tiny), ("long", other), (None, tiny)):
            got = c.infer(obs, schedule="constant", seed=3, policy=name)["actions"]
            np.testing.assert_allclose(got, policy.infer(obs, schedule="constant", seed=3), atol=1e-5)
        prefix = np.zeros((9, tiny.config.action_dim), np.float32)  # d = 9: fits H = 12, not H = 8
        assert len(list(c.stream(obs, delay=9, prefix=prefix, policy="long"))) == 12 - 9
        with pytest.raises(ProtocolError, match="horizon 8") as err:  # refused by the client, as the server would
            list(c.stream(obs, delay=9, prefix=prefix, policy="small"))
        assert err.value.code == "bad_delay"
        with pytest.raises(ServerError, match="unknown policy 'nope'"):
            c.infer(obs, policy="nope")
    with pytest.raises(InvalidArgumentError, match="non-empty mapping"):
        PolicyServer({})


def test_rows_of_several_policies_share_a_round_each_in_its_own_pass(tiny, tiny_policy):
    other = tiny_policy(horizon=12)
    requests = [(tiny, r) for r in _requests(tiny)[:3]] + [
        (other, dict(r, request_id=10 + k)) for k, r in enumerate(_requests(other)[:2])
    ]
    produced, errors, batch = _drain(BatchEngine(8), [(0, r["request_id"], p, r) for p, r in requests])
    assert not errors
    for policy, r in requests:
        _assert_same(_alone(policy, r), produced[r["request_id"]])
    assert [batch[r["request_id"]] for _, r in requests] == [3, 3, 3, 2, 2]


def test_faster_serve_serves_the_policies_it_is_given_by_name():
    from faster.errors import InvalidArgumentError
    from faster.policy import load_policy
    from faster.serving.server import _named_checkpoint
    from faster.serving.ws_client import PolicyClient, ServerError
    from faster.studies.demo import ServerProcess

    assert _named_checkpoint("arm=pick/rtc-train") == ("arm", "pick/rtc-train") and _named_checkpoint("pick") == (
        "pick",
        "pick",
    )
    for bad in ("=pick", "arm="):
        with pytest.raises(InvalidArgumentError, match="NAME=CHECKPOINT"):
            _named_checkpoint(bad)
    assert _named_checkpoint("pick", bare="catch") == ("catch", "pick")
    with pytest.raises(InvalidArgumentError, match="--weak-checkpoint takes NAME=CHECKPOINT"):
        _named_checkpoint("pick=", bare="catch", option="--weak-checkpoint")
    policies = ["--policy", "catch=reaction", "--policy", "pick=pick", "--max-batch", "4"]
    with ServerProcess(None, extra=[*policies, "--weak-checkpoint", "pick=pick"]) as srv:
        assert set(srv.info["policies"]) == {"catch", "pick"} and srv.info["model"] == "catch"
        pick = load_policy("pick")
        obs = dict(pick.example_observation(1), time=0.0)
        prior = np.zeros((3, pick.config.action_dim), np.float32)
        with PolicyClient(srv.uri) as c:
            assert list(c.metadata_frame.policies) == ["catch", "pick"]
            got = c.infer(obs, schedule="constant", seed=5, policy="pick")["actions"]
            bid = c.infer(obs, schedule="bid", prefix=prior, delay=0, seed=4, policy="pick")["actions"]
            with pytest.raises(ServerError, match="weak policy"):  # the weak policy is pick's, not catch's
                c.infer(dict(load_policy("reaction").example_observation(1), time=0.0), schedule="bid", prefix=prior)
        np.testing.assert_allclose(got, pick.infer(obs, schedule="constant", seed=5), atol=1e-4)
        pick.weak_policy = load_policy("pick")
        np.testing.assert_allclose(bid, pick.stream(obs, prefix=prior, schedule="bid", seed=4).chunk(), atol=1e-4)
    bad = subprocess.run(  # a weak policy for a name it does not serve
        [sys.executable, "-m", "faster", "serve", "--port", "0", *policies, "--weak-checkpoint", "arm=pick"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "--weak-checkpoint names 'arm'" in bad.stderr


def test_pi_r2_over_the_server_carries_each_connections_buffer_by_its_control_step(tiny):
    from faster.runtime.inference import Carry
    from faster.serving.server import PolicyServer, ServerConfig
    from faster.serving.ws_client import PolicyClient

    d, obs = 2, dict(tiny.example_observation(0), time=0.0)
    carry = Carry()

    def local(k, step, prefix):
        got = [
            p for p in generate(tiny, obs, k, schedule="pir2", delay=d, prefix=prefix, seed=k, carry=carry, step=step)
        ]
        return np.concatenate([p.delivery.actions for p in got if len(p.delivery.indices)])

    with PolicyServer(tiny, ServerConfig(port=0)) as srv, PolicyClient(srv.uri) as c, PolicyClient(srv.uri) as other:
        prefix = np.zeros((d, tiny.config.action_dim), np.float32)
        for k, step in enumerate((0, 2, 4)):  # the warm call, then calls exactly d steps apart
            want = local(k, step, prefix)
            # another connection's pi-R^2 calls in between do not touch this one's carry
            list(other.stream(obs, schedule="pir2", delay=d, prefix=prefix, seed=50 + k, step=7 * k))
            got = np.stack([a for _, a, _ in c.stream(obs, schedule="pir2", delay=d, prefix=prefix, seed=k, step=step)])
            assert len(got) == (tiny.config.horizon - d if k == 0 else d)  # a whole chunk, then d actions a call
            np.testing.assert_allclose(got, want, atol=1e-5)
            prefix = got[:d]


def test_bid_over_the_server_chooses_what_the_policy_chooses(tiny_policy):
    from faster.serving.server import PolicyServer, ServerConfig
    from faster.serving.ws_client import PolicyClient, ServerError

    policy = tiny_policy(fresh=True)
    obs = dict(policy.example_observation(0), time=0.0)
    prior = np.zeros((3, policy.config.action_dim), np.float32)
    with PolicyServer(policy, ServerConfig(port=0)) as srv, PolicyClient(srv.uri) as c:
        with pytest.raises(ServerError, match="weak policy"):
            c.infer(obs, schedule="bid", prefix=prior, delay=0)
        policy.weak_policy = tiny_policy(fresh=True)  # the same weights: the choice is still BID's
        got = c.infer(obs, schedule="bid", prefix=prior, delay=0, seed=4)["actions"]
    want = policy.stream(obs, prefix=prior, schedule="bid", seed=4).chunk()
    np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("where", ["_made", "_final_frames"])  # inside the engine's pass, and after it
def test_a_model_loop_that_fails_stops_the_server_instead_of_hanging_its_clients(tiny, monkeypatch, wait_until, where):
    from websockets.exceptions import ConnectionClosed

    from faster.serving import server as server_module
    from faster.serving.server import PolicyServer, ServerConfig
    from faster.serving.ws_client import PolicyClient

    def broken(self, outcome):
        raise RuntimeError("a bug in the frames")

    monkeypatch.setattr(server_module.PolicyServer, where, broken)
    srv = PolicyServer(tiny, ServerConfig(port=0)).start()
    try:
        with PolicyClient(srv.uri) as c, pytest.raises(ConnectionClosed):  # it goes down with the server
            list(c.stream(dict(tiny.example_observation(0), time=0.0), timeout=20))  # streamed: both run
        wait_until(lambda: srv._thread is not None and not srv._thread.is_alive(), 20, "the server to stop")
        assert isinstance(srv._failure, RuntimeError)
    finally:
        srv.stop()


def test_a_frame_due_now_never_overtakes_an_earlier_padded_frame_of_its_connection(tiny):
    """A round that runs past a padded frame's timer, then makes later frames of the same
    request that are due at once: they go out after it, in order."""
    import asyncio
    import time

    from faster.serving.server import PolicyServer, _Connection, _Job

    srv = PolicyServer(tiny)

    async def scenario():
        srv._loop = asyncio.get_running_loop()
        srv._scheduled = []
        conn = _Connection(0, asyncio.Queue())  # no socket: every frame goes through its queue
        job = _Job(conn, None, 0.0)
        conn.queued = 1
        srv._deliver([(job, b"partial k", time.perf_counter() + 0.005, 1, False)])
        time.sleep(0.02)  # the round that blocks the loop past that frame's timer
        now = time.perf_counter()
        srv._deliver([(job, b"partial k+1", now, 1, False), (job, b"final", now, 0, True)])
        while conn.out.qsize() < 3:
            await asyncio.sleep(0.001)
        return [conn.out.get_nowait()[0] for _ in range(3)], conn

    order, conn = asyncio.run(scenario())
    assert order == [b"partial k", b"partial k+1", b"final"]
    assert conn.timers == 0 and conn.queued == 0 and not srv._scheduled
