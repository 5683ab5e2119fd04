"""``dat-runtime security init``: mTLS and the router's access-control policy, on real sessions.

A router started from the generated ``router.json5`` listens on ``tls/127.0.0.1:<free port>``;
clients use the generated per-process configs.  Checked: a client without a certificate of the
run's CA cannot connect; agent 2's certificate cannot publish on (or declare the liveliness token
of) agent 3's keys, also during a lockstep run; a secured run's trace equals the simulator's.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import stat
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from dat_runtime import security
from dat_runtime.sim import simulate
from dat_runtime.transport import codec, keys
from dat_runtime.transport.loopback import free_tcp_ports
from dat_runtime.transport.zenoh_transport import make_config

from .conftest import paper, stop
from .helpers import Lines, agent_pid, cli, flood, monitor_pid, start, trace


def _json5(path: Path) -> dict:
    """A config written by ``security init`` (JSON after one ``//`` comment line)."""
    return json.loads("".join(ln for ln in path.read_text().splitlines(True) if ln[:2] != "//"))


def _write(path: Path, body: dict) -> Path:
    path.write_text(json.dumps(body))
    return path


@pytest.fixture
def secured(tmp_path: Path) -> Iterator[tuple[security.Layout, str]]:
    """A `security init` dir for 4 agents and its router, running: (layout, endpoint)."""
    (port,) = free_tcp_ports(1)
    endpoint = f"tls/127.0.0.1:{port}"
    layout = security.Layout(tmp_path / "pki")
    security.init(layout.root, 4, router=[endpoint])
    router = start("router", "--zenoh-config", str(layout.router_config()), "--announce")
    try:
        assert router.stdout.readline().strip() == "READY", router.stderr.read()
        yield layout, endpoint
        assert router.poll() is None, "the router died"
    finally:
        stop(router, grace_s=10)


def _open(config_file: Path, *, retry: bool = False) -> zenoh.Session:
    """A client session from a config file; without ``retry`` it fails at once (ZError) when no
    link to the router can be opened."""
    return zenoh.open(
        make_config(
            mode="client", config_file=config_file, connect_retry=retry, connect_timeout_ms=3000
        )
    )


def _refused(config_file: Path) -> bool:
    """True if a client with this config cannot open a link to the router."""
    try:
        session = _open(config_file)
    except zenoh.ZError as e:
        return "Unable to connect" in str(e)
    session.close()
    return False


def test_init_writes_a_ca_certificates_private_keys_and_configs(tmp_path: Path) -> None:
    out = tmp_path / "pki"
    res = cli(
        "security",
        "init",
        "--agents",
        "3",
        "--out",
        str(out),
        "--hosts",
        "10.1.2.3",
        "--hosts",
        "node-a.example",
        "--router",
        "tls/10.9.9.9:7447",
        "--days",
        "30",
    )
    assert res.returncode == 0, res.stderr
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    names = ["router", "monitor", "agent-0", "agent-1", "agent-2"]
    for name in [*names, "ca"]:
        mode = stat.S_IMODE((out / f"{name}-key.pem").stat().st_mode)
        assert mode == 0o600, (name, oct(mode))
    now = dt.datetime.now(dt.UTC)
    for name in names:
        cert = x509.load_pem_x509_certificate((out / f"{name}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)  # raises unless signed by this CA
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == name
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        ips = {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
        dns = set(san.get_values_for_type(x509.DNSName))
        assert {"127.0.0.1", "::1", "10.1.2.3"} <= ips and {"localhost", "node-a.example"} <= dns
        assert ("10.9.9.9" in ips) == (name == "router")  # the router's own address
        days = (cert.not_valid_after_utc - now).total_seconds() / 86400
        assert 29.9 < days <= 30.0
        assert cert.not_valid_before_utc <= now
    for name in names:  # every config is accepted by Zenoh
        zenoh.Config.from_file(str(out / f"{name}.json5"))
    agent = _json5(out / "agent-1.json5")
    assert agent["mode"] == "client" and agent["connect"]["endpoints"] == ["tls/10.9.9.9:7447"]
    tls = agent["transport"]["link"]["tls"]
    assert tls["enable_mtls"] and tls["connect_certificate"] == str(out.resolve() / "agent-1.pem")
    acl = _json5(out / "router.json5")["access_control"]
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert [s["cert_common_names"] for s in acl["subjects"]] == [[n] for n in names[1:]]
    # an existing CA is kept unless --overwrite; bad input is refused before anything is written
    before = (out / "ca.pem").read_bytes()
    res = cli("security", "init", "--agents", "3", "--out", str(out))
    assert res.returncode == 2 and "already holds a CA" in res.stderr
    assert (out / "ca.pem").read_bytes() == before
    bad = tmp_path / "bad"
    res = cli("security", "init", "--agents", "2", "--out", str(bad), "--hosts", "a b")
    assert res.returncode == 2 and "--hosts 'a b'" in res.stderr and not bad.exists()
    res = cli("security", "init", "--agents", "2", "--out", str(bad), "--router", "tcp/h:1")
    assert res.returncode == 2 and "expected tls/HOST:PORT" in res.stderr and not bad.exists()


def test_a_client_without_a_valid_certificate_cannot_connect(
    secured: tuple[security.Layout, str], tmp_path: Path
) -> None:
    layout, endpoint = secured
    good = layout.agent_config(0)
    with _open(good) as s:  # the control: the same settings with the agent's own certificate
        assert s.info.routers_zid()

    body = _json5(good)
    tls = body["transport"]["link"]["tls"]
    no_cert = {k: v for k, v in tls.items() if not k.startswith("connect_")}
    other = security.Layout(tmp_path / "other")  # another CA's certificate, same common name
    security.init(other.root, 4, router=[endpoint])
    forged = tls | {
        "connect_certificate": str(other.cert("agent-0")),
        "connect_private_key": str(other.key("agent-0")),
    }

    def with_tls(t: dict) -> dict:
        return body | {"transport": {"link": {"protocols": ["tls"], "tls": t}}}

    cases = {
        "no certificate": with_tls(no_cert),
        "no certificate, no mTLS": with_tls(no_cert | {"enable_mtls": False}),
        "another CA's certificate": with_tls(forged),
        "plain TCP to the TLS port": body
        | {
            "connect": {"endpoints": [endpoint.replace("tls/", "tcp/")]},
            "transport": {"link": {"protocols": ["tcp"]}},
        },
    }
    refused = {
        what: _refused(_write(tmp_path / f"case{i}.json5", cfg))
        for i, (what, cfg) in enumerate(cases.items())
    }
    assert all(refused.values()), refused
    with _open(good) as s:  # the router still serves valid clients
        assert s.info.routers_zid()


def test_an_agents_certificate_publishes_only_on_its_own_keys(
    secured: tuple[security.Layout, str],
) -> None:
    layout, _ = secured
    run = "acl"
    heard: list[tuple[str, bytes]] = []
    tokens: list[tuple[str, zenoh.SampleKind]] = []
    tel: list[str] = []
    measured: list[str] = []  # agent 2's fake measurements for agent 3, if any got through

    def measure(sample: zenoh.Sample) -> None:
        measured.append(str(sample.key_expr))

    every_measurement = f"dat/{run}/agent/*/measurement"
    with (
        _open(layout.agent_config(3), retry=True) as a3,
        _open(layout.monitor_config(), retry=True) as mon,
        _open(layout.agent_config(2), retry=True) as a2,
    ):
        subs = [
            a3.declare_subscriber(every_measurement, measure),
            mon.declare_subscriber(every_measurement, measure),
            a3.declare_subscriber(
                keys.all_predicted(run),
                lambda s: heard.append((str(s.key_expr), s.payload.to_bytes())),
            ),
            a3.liveliness().declare_subscriber(
                keys.all_alive(run),
                lambda s: tokens.append((str(s.key_expr), s.kind)),
                history=True,
            ),
            mon.declare_subscriber(keys.all_telemetry(run), lambda s: tel.append(str(s.key_expr))),
        ]
        own = a2.declare_publisher(keys.predicted(run, 2))
        end = time.monotonic() + 20
        while not own.matching_status.matching and time.monotonic() < end:
            time.sleep(0.01)
        assert own.matching_status.matching
        token_2 = a2.liveliness().declare_token(keys.alive(run, 2))
        token_3 = a2.liveliness().declare_token(keys.alive(run, 3))
        for k in range(50):
            own.put(b"own %d" % k)
            a2.put(keys.predicted(run, 3), b"spoofed %d" % k)
            a2.put(keys.telemetry(run, 2), b"t")
            a2.put(keys.telemetry(run, 3), b"t")
            a2.put(keys.measurement(run, 3), b"m")
        end = time.monotonic() + 10
        while (len(heard) < 50 or len(tel) < 50) and time.monotonic() < end:
            time.sleep(0.01)
        time.sleep(0.3)  # anything the router let through would be in by now
        got = (list(heard), list(tel), list(tokens), list(measured))
        for obj in (*subs, token_2, token_3, own):
            obj.undeclare()
    heard, tel, tokens, measured = got
    assert measured == []
    assert heard == [(keys.predicted(run, 2), b"own %d" % k) for k in range(50)]
    assert tel == [keys.telemetry(run, 2)] * 50
    assert tokens == [(keys.alive(run, 2), zenoh.SampleKind.PUT)]


def _secured_run(layout: security.Layout, out: Path, run: str, steps: int, seed: int):
    return cli(
        "run",
        "--security-dir",
        str(layout.root),
        "--steps",
        str(steps),
        "--seed",
        str(seed),
        "--set",
        f"runtime.run='{run}'",
        "--out",
        str(out),
    )


def test_a_secured_run_equals_the_plain_run(
    secured: tuple[security.Layout, str], tmp_path: Path
) -> None:
    layout, _ = secured
    steps, seed = 300, 17
    out = tmp_path / "secured"
    res = _secured_run(layout, out, "secured", steps, seed)
    assert res.returncode == 0, res.stderr
    sim = simulate(paper(), trials=1, steps=steps, seed=seed)
    np.testing.assert_allclose(trace(out, steps)["x"], sim.x[:, 0], atol=1e-9, rtol=0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True
    net = summary["network"]["per_agent"]
    assert sum(net["lost"]) == 0 and sum(net["invalid"]) == 0 and sum(net["injected_drops"]) > 0


def test_agent_2s_certificate_cannot_inject_agent_3s_predictions_into_a_run(
    secured: tuple[security.Layout, str], tmp_path: Path
) -> None:
    """A rogue holding agent 2's certificate floods agent 3's prediction key with well-formed
    predictions for the coming steps (accepted, they would change the trace) and garbage; none
    arrives, and the trace is the simulator's."""
    layout, _ = secured
    run, steps, seed, n = "rogue2", 300, 8, paper().stages
    rid = codec.run_id(run)
    sent = {"spoofed": 0, "garbage": 0}
    real: list[int] = []  # agent 0's genuine predictions, heard by the rogue: it is inside
    with _open(layout.agent_config(2), retry=True) as rogue:
        sub = rogue.declare_subscriber(keys.predicted(run, 0), lambda s: real.append(1))
        pub = rogue.declare_publisher(keys.predicted(run, 3))
        rng = np.random.default_rng(1)

        def spoof(i: int) -> None:
            pub.put(codec.encode_prediction(rid, 3, i % steps, rng.normal(size=n) * 1e3))
            pub.put(rng.bytes(int(rng.integers(0, 100))))
            sent["spoofed"] += 1
            sent["garbage"] += 1

        try:
            with flood(spoof, pause_s=0.0005):
                out = tmp_path / "attacked"
                res = _secured_run(layout, out, run, steps, seed)
        finally:
            sub.undeclare()
            pub.undeclare()
    assert res.returncode == 0, res.stderr
    assert min(sent.values()) > 100, sent
    assert len(real) > 100  # the rogue was connected and admitted as agent 2 the whole time
    sim = simulate(paper(), trials=1, steps=steps, seed=seed)
    np.testing.assert_allclose(trace(out, steps)["x"], sim.x[:, 0], atol=1e-9, rtol=0)
    net = json.loads((out / "summary.json").read_text())["network"]["per_agent"]
    # a spoofed prediction that got through would be counted (invalid, late) or used (trace)
    assert sum(net["invalid"]) == 0 and sum(net["late"]) == 0 and sum(net["lost"]) == 0


def test_the_policy_for_one_run_and_a_run_without_the_files(tmp_path: Path) -> None:
    acl = security.router_policy(2, run="r1")
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["agent-1-publish"]["key_exprs"] == [
        "dat/r1/agent/1/predicted",
        "dat/r1/agent/1/telemetry",
    ]
    assert rules["agent-1-publish"]["flows"] == ["ingress"]
    assert rules["agent-1-token"]["key_exprs"] == ["dat/r1/alive/1"]
    assert {p["id"]: p["subjects"] for p in acl["policies"]} == {
        "monitor": ["monitor"],
        "agent-0": ["agent-0"],
        "agent-1": ["agent-1"],
    }
    res = cli("security", "init", "--agents", "2", "--out", str(tmp_path / "x"), "--run", "a/b")
    assert res.returncode == 2 and "run name 'a/b'" in res.stderr
    security.init(tmp_path / "three", 3)  # the paper's graph has 4 agents
    res = cli("run", "--security-dir", str(tmp_path / "three"), "--out", str(tmp_path / "o"))
    assert res.returncode == 2 and "missing agent-3.json5" in res.stderr


def test_agent_and_monitor_take_the_zenoh_mode_of_their_config_file(tmp_path: Path) -> None:
    import json

    from dat_runtime.runtime.session import Network

    def mode(config_file: Path | None, flag: str | None) -> str:
        net = Network(mode=flag, config_file=str(config_file) if config_file else None)
        return json.loads(net.zenoh_config().get_json("mode"))

    layout = security.Layout(tmp_path / "pki")
    security.init(layout.root, 1)
    assert mode(layout.agent_config(0), None) == "client"
    assert mode(layout.router_config(), None) == "router"
    assert mode(layout.agent_config(0), "peer") == "peer"  # the flag wins
    assert mode(None, None) == "peer"
    assert mode(_write(tmp_path / "empty.json5", {}), None) == "peer"


def test_a_secured_run_survives_a_killed_monitor_and_a_killed_agent(
    secured: tuple[security.Layout, str], tmp_path: Path
) -> None:
    """Recovery under the router's access-control policy: in a secured lockstep run the monitor is
    SIGKILLed mid-run and restarted by the launcher (it recovers what it missed from the agents'
    telemetry caches: @adv queries, heartbeats; it acks under its token), then agent 2 is
    SIGKILLed and restarted (its neighbours hold for it; it learns the step from their `latest`
    queryables).  Every step of every agent that stayed up is in the results, the restarted
    agent's from its rejoin on, and its error comes back under the bound."""
    from dat_runtime.core import theory
    from dat_runtime.runtime import journal as jr

    layout, _ = secured
    steps, seed, victim, out = 4000, 11, 2, tmp_path / "recover"
    args = ["run", "--security-dir", str(layout.root), "--steps", str(steps), "--seed", str(seed)]
    args += ["--restart", "on-failure", "--set", "runtime.run='recover'", "--out", str(out)]
    # batches of 10 steps: the monitor's outage then spans batches it must recover from the caches
    args += ["--set", "runtime.telemetry_every=10"]
    # the neighbours hold for the killed agent up to the timeout (docs/runtime.md, "Restarts"): a
    # restart (a fresh interpreter, its TLS sessions) on a loaded machine can take longer than 10 s
    args += ["--set", "runtime.timeout_s=60"]
    proc = start(*args)
    try:
        err = Lines(proc.stderr)
        journal = out / jr.NAME
        end = time.monotonic() + 120
        while not (journal.exists() and journal.stat().st_size > 20_000):
            assert proc.poll() is None and time.monotonic() < end, err.text()
            time.sleep(0.02)
        pid = monitor_pid(out)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        assert err.wait_for(lambda x: "restarting it" in x, 60), err.text()
        pid = agent_pid(proc.pid, victim)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        stdout = Lines(proc.stdout)
        proc.wait(timeout=240)
        stdout.until_closed(30)
        err.until_closed(30)
    finally:
        stop(proc)
    assert proc.returncode == 0, err.text()
    # every agent got the restarted monitor's receipt (acks pass the policy): none waited it out
    assert "(runtime.monitor_outage_s); exiting" not in err.text()
    summary = json.loads((out / "summary.json").read_text())
    rec, faults = summary["recovery"], summary["faults"]
    a = faults["per_agent"][victim]
    print("recovery", rec, "agent 2", a)
    assert rec["monitor_starts"] == 2 and rec["records_from_journal"] > 0
    assert rec["records_recovered"] > 0  # from the caches, through the router's policy
    assert (a["failures"], a["restarts"], a["finished"]) == (1, 1, True)
    assert a["neighbours_saw_gone"] == 2 and a["neighbours_saw_back"] == 2
    start_step = a["rejoined_at"]
    assert 0 < start_step < steps - 1000
    t = trace(out, steps)
    x, r = t["x"], t["r"]
    for i in (0, 1, 3):
        assert np.isfinite(x[:, i]).all(), i
    assert np.isfinite(x[start_step:, victim]).all()
    missing = steps - int(np.isfinite(x[:, victim]).sum())
    assert summary["network"]["missing_telemetry"] == missing
    params = paper()
    bound = theory.bound(theory.analyse(params), params.r_star, params.stages)
    error = np.abs(x[-200:, victim] - r[-200:].mean(axis=1))
    assert error.mean() < bound, (error.mean(), bound)
