"""Replicas behind a real nginx on loopback: the configuration, readiness gating, the token and
per-replica metrics through it, and the failover run's short form (robots in closed loop, one
replica killed, then one drained; no action late or out of order).

nginx is Debian's package; `.ci/run` installs it and sets ``FASTER_REQUIRE_NGINX=1``, so that
in CI a missing nginx fails these tests instead of skipping them."""

import os
import shutil
import subprocess
import urllib.error
import urllib.request

import pytest

from faster.errors import InvalidArgumentError, ServerError
from faster.serving.balancer import Balancer, nginx_config
from faster.serving.server import PolicyServer, ServerConfig

NGINX = shutil.which("nginx") or ("/usr/sbin/nginx" if os.path.exists("/usr/sbin/nginx") else None)
if NGINX is None and os.environ.get("FASTER_REQUIRE_NGINX") == "1":
    raise RuntimeError("FASTER_REQUIRE_NGINX=1 but nginx is not installed (apt-get install nginx-light)")
needs_nginx = pytest.mark.skipif(NGINX is None, reason="nginx is not installed (apt-get install nginx-light)")


def _get(url: str, token: str | None = None) -> tuple[int, str]:
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=5) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


def test_the_configuration_names_every_replica_and_is_refused_on_bad_input(tmp_path):
    text = nginx_config(["127.0.0.1:8001", "10.0.0.2:8002"], 8000, prefix=tmp_path, down=[1])
    assert "server 127.0.0.1:8001 max_fails=1 fail_timeout=2s;" in text
    assert "server 10.0.0.2:8002 max_fails=1 fail_timeout=2s down;" in text
    assert "proxy_next_upstream error timeout http_502 http_503;" in text
    assert "proxy_set_header Upgrade $http_upgrade;" in text and "listen 127.0.0.1:8000;" in text
    assert "proxy_pass http://10.0.0.2:8002/$1$is_args$args;" in text  # /replicas/1/metrics
    assert f"pid {tmp_path / 'nginx.pid'};" in text
    assert "pid " not in nginx_config(["127.0.0.1:8001"], 8000)  # for a system nginx: its own paths
    for bad in ([], ["localhost"], ["127.0.0.1:0x1"], ["127.0.0.1:70000"]):
        with pytest.raises(InvalidArgumentError):
            nginx_config(bad, 8000)
    with pytest.raises(InvalidArgumentError, match="index"):
        nginx_config(["127.0.0.1:8001"], 8000, down=[1])


@needs_nginx
def test_nginx_accepts_the_configuration(tmp_path):
    conf = tmp_path / "nginx.conf"
    for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"):
        (tmp_path / kind).mkdir()
    conf.write_text(nginx_config(["127.0.0.1:8001", "127.0.0.1:8002"], 8000, prefix=tmp_path))
    test = subprocess.run([NGINX, "-t", "-p", str(tmp_path), "-c", str(conf)], capture_output=True, text=True)
    assert test.returncode == 0, test.stderr


@needs_nginx
def test_through_nginx_the_token_passes_metrics_are_per_replica_and_a_replica_not_ready_gets_no_robot(
    tiny, wait_until, monkeypatch
):
    import threading

    from faster.serving.ws_client import PolicyClient

    gate = threading.Event()
    warm_up = PolicyServer._warm_up

    def held(self):  # replica 1 (the only one with a warm-up) warms up until the test lets it
        gate.wait(30)
        warm_up(self)

    monkeypatch.setattr(PolicyServer, "_warm_up", held)
    a = PolicyServer(tiny, ServerConfig(port=0, token="s3cret")).start()  # ready once listening
    b = PolicyServer(tiny, ServerConfig(port=0, token="s3cret", warmup=True)).start()  # warming up
    try:
        with Balancer([f"127.0.0.1:{a.port}", f"127.0.0.1:{b.port}"], check_interval=0.05) as lb:
            assert lb.ready == {0}
            obs = dict(tiny.example_observation(0), time=0.0)
            clients = [PolicyClient(lb.uri, token="s3cret") for _ in range(4)]
            try:
                for c in clients:
                    assert c.infer(obs)["actions"].shape == (tiny.config.horizon, tiny.config.action_dim)
                assert a.stats.connections == 4 and b.stats.connections == 0  # none to the warming one
                with pytest.raises(ServerError):  # the token is checked by the replica behind nginx
                    PolicyClient(lb.uri, token="wrong")
                gate.set()
                wait_until(lambda: lb.ready == {0, 1}, 10, "the balancer to route to the warmed replica")

                def one_more() -> bool:  # the next robots go to the warmed one (least connections)
                    clients.append(PolicyClient(lb.uri, token="s3cret"))
                    assert clients[-1].infer(obs)["valid"] == tiny.config.horizon
                    return b.stats.connections >= 1

                wait_until(one_more, 10, "a robot on the warmed replica")
            finally:
                for c in clients:
                    c.close()
            for i, srv in enumerate((a, b)):  # each replica's own counters, through the balancer
                status, text = _get(f"http://127.0.0.1:{lb.port}/replicas/{i}/metrics", token="s3cret")
                assert status == 200 and f"faster_connections_total {float(srv.stats.connections)}" in text
            assert _get(f"http://127.0.0.1:{lb.port}/replicas/0/metrics")[0] == 401  # no token, no metrics
            assert _get(f"http://127.0.0.1:{lb.port}/replicas/1/readyz") == (200, "ready\n")
            assert _get(f"http://127.0.0.1:{lb.port}/balancer/healthz") == (200, "OK\n")
    finally:
        a.stop()
        b.stop()


@needs_nginx
@pytest.mark.slow
def test_failover_in_closed_loop_no_action_late_or_out_of_order():
    from faster.studies.failover import Fault, failover_run

    report = failover_run(
        robots=3, duration=8.0, faults=[Fault("kill", None, 2.0), Fault("drain", None, 4.0)], progress=False
    )
    kill, drain = report["faults"]
    assert kill["time"] is not None and kill["back"] is not None  # killed, restarted, ready again
    assert drain["time"] is not None and drain["exited"] is not None and drain["exited"] - drain["time"] < 7.0
    rows = report["per_robot"]
    assert all(r["errors"] == [] for r in rows)
    assert sum(r["late"] for r in rows) == 0 and sum(r["out_of_order"] for r in rows) == 0
    assert all(r["episodes"] >= 1 for r in rows)
    assert sum(r["ticks"] for r in rows) > 3 * 6.0 * 30 * 0.9  # the robots ran their control loops
    assert all(n >= 1 for n in report["totals"]["robots_hit"])  # each fault took the busiest replica's robots
    assert report["totals"]["never_recovered"] == 0  # and each of them ran a new replica's action after it
    for r in rows:
        for hit, ms in zip(r["hit"], r["first_action_after_fault_ms"]):
            assert (ms is not None) == hit and (ms is None or 0 < ms < 5000)
