"""deploy/compose.yaml brought up for real: router, 4 agents and the monitor, each in its own
container from the runtime image, on the compose network, under podman's Docker API (the engine of
tests/containers.py), with the commands deploy/README.md gives a user:

    docker compose -f deploy/compose.yaml up -d
    docker compose -f deploy/compose.yaml cp monitor:/results/run ./results-run
    docker compose -f deploy/compose.yaml down -v

The run finishes, its results come off the volume, and the trace equals ``simulate --trials 1``
with the same seed to 1e-9.  While it runs the engine reports every container healthy (the
image's HEALTHCHECK, run by ``podman healthcheck run``: the periodic timers need systemd, which is
absent here, and read back with ``docker inspect``).  ``down -v`` leaves nothing behind.

Faults inside the deployment: an agent container crashed under the realtime clock and restarted
by the engine's policy (it rejoins; the monitor's ``faults`` section records it), an agent
frozen past the lease (unhealthy, then healthy again), the router restarted under lockstep (the
clients come back, the trace is the simulator's) and, with deploy/compose.sites.yaml, the router
cut from site B under the realtime clock (the outage's messages lost, within bounds derived from
the lease and Zenoh's connection settings; nothing on site A's link).  A test that fails keeps
every container's log.
"""

from __future__ import annotations

import inspect
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh

from dat_runtime import config
from dat_runtime.runtime import journal_file
from dat_runtime.settings import MonitorSettings
from dat_runtime.sim import simulate
from dat_runtime.transport import codec
from dat_runtime.transport.zenoh_transport import make_config
from tests.conftest import paper, wait_for
from tests.containers import (  # noqa: F401  (fixtures)
    ROOT,
    Engine,
    compose_binary,
    engine,
    require,
    run,
    runtime_image,
)
from tests.helpers import cli, trace

pytestmark = pytest.mark.slow

COMPOSE = ROOT / "deploy" / "compose.yaml"
SERVICES = ("router", "agent-0", "agent-1", "agent-2", "agent-3", "monitor")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Project:
    """One compose project on the engine: ``docker compose -p NAME -f FILE …``."""

    engine: Engine
    name: str
    files: tuple[Path, ...]
    env: dict[str, str]
    docker: str

    def compose(
        self, *args: str, timeout: float = 300, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        files = [a for f in self.files for a in ("-f", str(f))]
        return run(self.docker, "compose", "-p", self.name, *files, *args,
                   timeout=timeout, env=self.env, check=check)  # fmt: skip

    def container(self, service: str) -> str:
        return f"{self.name}-{service}-1"

    def inspect(self, service: str) -> dict:
        res = run(self.docker, "inspect", self.container(service), env=self.env)
        return json.loads(res.stdout)[0]

    def health(self, service: str) -> str:
        """Run the image's HEALTHCHECK now (podman) and read the status the engine records."""
        self.engine.podman("healthcheck", "run", self.container(service), check=False)
        res = run(self.docker, "inspect", "--format", "{{.State.Health.Status}}",
                  self.container(service), env=self.env)  # fmt: skip
        return res.stdout.strip()

    def keep_logs(self, where: Path) -> list[Path]:
        """Each service's container log (with timestamps) written to ``where``, while its
        container is still there (``down -v`` removes it); the files written."""
        where.mkdir(parents=True, exist_ok=True)
        kept = []
        for service in SERVICES:
            res = self.compose("logs", "--timestamps", "--no-color", service, check=False)
            if res.returncode == 0 and (res.stdout or res.stderr):
                kept.append(where / f"{service}.log")
                kept[-1].write_text(res.stdout + res.stderr)
        return kept

    def left_behind(self) -> dict[str, list[str]]:
        """Containers, networks and volumes of this project still on the engine."""
        label = f"label=com.docker.compose.project={self.name}"
        out = {}
        for kind, cmd in (
            ("containers", ["ps", "-a", "--filter", label, "--format", "{{.Names}}"]),
            ("networks", ["network", "ls", "--filter", label, "--format", "{{.Name}}"]),
            ("volumes", ["volume", "ls", "--filter", label, "--format", "{{.Name}}"]),
        ):
            out[kind] = self.engine.podman(*cmd).stdout.split()
        return out


@pytest.fixture
def project(engine: Engine, runtime_image: str, tmp_path: Path) -> Iterator[Project]:  # noqa: F811
    binary = compose_binary()
    docker = shutil.which("docker")
    require(binary is not None, "compose-go is not installed (the deploy extra)")
    require(docker is not None, "no docker CLI on PATH")
    plugins = tmp_path / "docker" / "cli-plugins"
    plugins.mkdir(parents=True)
    (plugins / "docker-compose").symlink_to(binary)
    env = {
        **engine.env,
        "DOCKER_HOST": engine.docker_host(),
        "DOCKER_CONFIG": str(tmp_path / "docker"),
        "DAT_IMAGE": runtime_image,
        "DAT_ROUTER_PORT": str(_free_port()),
    }
    p = Project(engine, f"dattest{os.getpid()}", (COMPOSE,), env, docker)
    try:
        yield p
    finally:
        # a test that passed has brought its project down; one that failed left its containers,
        # whose logs say why: keep them (under the test's tmp_path) and print them
        for log in p.keep_logs(tmp_path / "container-logs"):
            print(f"--- {log.stem} ({log}) ---\n{log.read_text()[-20_000:]}")
        p.compose("down", "-v", "--timeout", "10", check=False)


def _exited(p: Project, service: str) -> bool:
    return p.inspect(service)["State"]["Status"] == "exited"


def test_compose_up_runs_the_paper_example_and_down_leaves_nothing(
    project: Project, tmp_path: Path, capsys
) -> None:
    p, steps, seed = project, 8000, 5
    p.env["DAT_RUN_SET"] = json.dumps([f"run.steps={steps}", f"run.seed={seed}"])
    p.compose("up", "-d", "--no-build", "--pull", "never")
    healthy: set[str] = set()

    def check(s: str) -> None:
        status = p.health(s)
        assert status != "unhealthy", f"{s} unhealthy: {p.inspect(s)['State']}"
        if status == "healthy":
            healthy.add(s)
        else:
            assert not _exited(p, s), f"{s} exited before it was ever healthy"

    def all_healthy() -> bool:
        # all at once: the run must not end before each has been checked
        with ThreadPoolExecutor(len(SERVICES)) as pool:
            list(pool.map(check, [s for s in SERVICES if s not in healthy]))
        return len(healthy) == len(SERVICES)

    wait_for(all_healthy, 300, "every container healthy", every=0.5)
    agents = [s for s in SERVICES if s.startswith("agent")]
    state = p.inspect("agent-0")["State"]
    rss_mb = 0.0
    status = Path(f"/proc/{state['Pid']}/status")
    if state["Running"] and status.exists():
        rss_mb = next(
            int(line.split()[1]) / 1024 for line in status.read_text().splitlines()
            if line.startswith("VmRSS:")
        )  # fmt: skip
    wait_for(lambda: all(_exited(p, s) for s in [*agents, "monitor"]), 900, "the run's end", 2.0)
    for s in [*agents, "monitor"]:
        code = p.inspect(s)["State"]["ExitCode"]
        assert code == 0, f"{s} exited {code}:\n" + p.compose("logs", s, check=False).stdout[-3000:]
    assert p.inspect("router")["State"]["Running"]  # restart: unless-stopped; down stops it

    out = tmp_path / "results-run"
    p.compose("cp", "monitor:/results/run", str(out))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["source"] == "run" and summary["complete"] is True
    got = trace(out, steps=steps)
    sim = simulate(paper(f"run.steps={steps}"), trials=1, steps=steps, seed=seed)
    np.testing.assert_allclose(got["x"], sim.x[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(got["r"], sim.r[:, 0], atol=1e-12, rtol=0)
    np.testing.assert_allclose(got["r_hat"], sim.r_hat[:, 0], atol=1e-9, rtol=0)

    p.compose("down", "-v", "--timeout", "10")
    assert p.left_behind() == {"containers": [], "networks": [], "volumes": []}
    with capsys.disabled():
        print(f"\n[compose] agent 0 container RSS while running: {rss_mb:.0f} MB")


def test_a_monitor_whose_viewer_is_absent_exits_0_with_its_results(tmp_path: Path) -> None:
    """The dashboard override's monitor without its viewer: the run and the results go on, the
    sink drops the dashboard data instead of flushing it (said in one line), exit status 0."""
    out = tmp_path / "run"
    res = cli("run", "--steps", "40", "--out", str(out),
              "--rerun", "connect rerun+http://viewer.invalid:9876/proxy")  # fmt: skip
    said = res.stdout + res.stderr
    assert res.returncode == 0, said
    assert "viewer at rerun+http://viewer.invalid:9876/proxy is not reachable" in said
    assert "Flush timed out" not in said  # no flush was waited out
    assert (out / "trace.parquet").is_file()


def _pid1(p: Project, service: str) -> int:
    return int(p.inspect(service)["State"]["Pid"])


def _beat(p: Project, service: str) -> dict:
    """The service's heartbeat file ({} while it has none, or its container is not running)."""
    res = p.engine.podman("exec", p.container(service), "cat", "/tmp/dat-heartbeat.json",
                          check=False)  # fmt: skip
    try:
        return json.loads(res.stdout) if res.returncode == 0 else {}
    except ValueError:  # caught between two writes of another process's file
        return {}


def _running_step(p: Project, service: str) -> int:
    """The step the service's loop is at (−1 before its loop runs)."""
    beat = _beat(p, service)
    return int(beat["step"]) if beat.get("phase") == "running" and beat.get("step") else -1


def _all_exit_0(p: Project, services: list[str], timeout: float) -> None:
    wait_for(lambda: all(_exited(p, s) for s in services), timeout, "the run's end", 2.0)
    for s in services:
        code = p.inspect(s)["State"]["ExitCode"]
        assert code == 0, f"{s} exited {code}:\n" + p.compose("logs", s, check=False).stdout[-3000:]


def _realtime(steps: int, period_ms: int, lead_s: float = 45.0) -> list[str]:
    """DAT_RUN_SET of a realtime run whose common start is ``lead_s`` from now (every container
    started and waiting by then, on a loaded machine)."""
    return [f"run.steps={steps}", "runtime.clock='realtime'", f"runtime.period_ms={period_ms}",
            f"runtime.start_at={time.time() + lead_s}"]  # fmt: skip


AGENTS = [s for s in SERVICES if s.startswith("agent")]
UNRESPONSIVE = "Unable to push non droppable network message"
"""What Zenoh logs (an error, in the router's log) when it closes a session whose queue stayed
full for ``block.wait_before_close``."""


def test_a_crashed_agent_container_is_restarted_by_its_policy_and_rejoins(
    project: Project, tmp_path: Path
) -> None:
    """Under the realtime clock with ``DAT_AGENT_RESTART=on-failure``: agent 2's PID 1 is
    SIGKILLed from the host mid-run (a crash; ``docker kill`` would be a manual stop).  The
    engine's restart policy starts its container again with the same command and environment;
    the agent finds the run's common start time past and joins the run under way with fresh
    state; every agent finishes, and the monitor's ``faults`` section records the second
    process, the step it rejoined at and the steps missed in between."""
    p, steps, period_ms, victim = project, 700, 100, 2
    p.env["DAT_AGENT_RESTART"] = "on-failure"
    p.env["DAT_RUN_SET"] = json.dumps(_realtime(steps, period_ms))
    p.compose("up", "-d", "--no-build", "--pull", "never")
    service = f"agent-{victim}"
    wait_for(lambda: _running_step(p, service) >= 100, 300, "agent 2 past step 100", 0.5)
    killed_after = _running_step(p, service)
    first_pid = _pid1(p, service)
    os.kill(first_pid, signal.SIGKILL)

    def restarted() -> bool:
        info = p.inspect(service)
        return info["RestartCount"] >= 1 and info["State"]["Running"]

    wait_for(restarted, 120, "agent 2's container restarted by its policy", 0.5)
    assert _pid1(p, service) != first_pid
    # the engine's health check sees the new process (waiting for its neighbours, then running)
    wait_for(lambda: p.health(service) == "healthy", 120, "agent 2 healthy again", 1.0)
    _all_exit_0(p, [*AGENTS, "monitor"], 600)
    assert p.inspect(service)["RestartCount"] == 1
    said = p.compose("logs", service, check=False)
    assert "joining it under way" in said.stdout + said.stderr
    assert "rejoining at step" in said.stdout + said.stderr

    out = tmp_path / "results-run"
    p.compose("cp", "monitor:/results/run", str(out))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps_recorded"] == steps
    x = trace(out, steps=steps)["x"]
    faults = summary["faults"]
    assert faults["observed_by"] == "monitor" and faults["agent_restarts"] == 1
    a = faults["per_agent"][victim]
    rejoin = a["rejoined_at"]
    print(f"\nagent 2 killed after step {killed_after}, rejoined at {rejoin}: {a}")
    assert a["restarts"] == 1 and a["finished"] is True
    assert [q["first_step"] for q in a["processes"]] == [0, rejoin]
    assert killed_after < rejoin < steps
    # its first process ran at least to where it was seen before the kill; the second from its
    # rejoin to the end; the steps between are missing, and only those
    first, second = a["processes"]
    assert killed_after <= first["steps"] < rejoin and second["steps"] == steps - rejoin
    gap = np.flatnonzero(np.isnan(x[:, victim]))
    assert a["steps_missing"] == gap.size > 0  # the clock went on while it restarted
    assert gap[0] >= killed_after and gap[-1] < rejoin
    for i in set(range(4)) - {victim}:  # the others: one process, every step
        b = faults["per_agent"][i]
        assert (b["restarts"], b["steps_missing"], b["finished"]) == (0, 0, True), b
        assert np.isfinite(x[:, i]).all(), i
    # every step each neighbour's message was received or lost, over both of agent 2's processes
    net, recorded = summary["network"]["per_agent"], np.isfinite(x).sum(axis=0)
    for i, degree in enumerate((1, 2, 2, 1)):
        assert net["received"][i] + net["lost"][i] == degree * recorded[i], (i, net)
    p.compose("down", "-v", "--timeout", "10")
    assert p.left_behind() == {"containers": [], "networks": [], "volumes": []}


def test_a_router_restarted_mid_run_lockstep_clients_reconnect_and_the_trace_is_the_simulators(
    project: Project, tmp_path: Path
) -> None:
    """The router container stopped while a lockstep run goes, for longer than the monitor's
    idle timeout (as a restart on a loaded host can take), and started again: every agent and
    the monitor lose their router, and the new container has a new address on the compose
    network.  The clients reconnect by themselves (Zenoh resolves ``router`` again at each
    attempt), the agents hold meanwhile (``hold_when_cut_off``, bounded by ``runtime.timeout_s``,
    raised here above the outage), the monitor waits for them (its quiet time starts only
    ``max(ready_timeout_s, timeout_s)`` after it lost its router), nothing is lost, and the trace
    equals ``simulate --trials 1`` with the same seed to 1e-9."""
    p, steps, seed, hold_s = project, 4000, 7, 180
    p.env["DAT_RUN_SET"] = json.dumps(
        [f"run.steps={steps}", f"run.seed={seed}", f"runtime.timeout_s={hold_s}"]
    )
    idle_s = MonitorSettings.model_fields["idle_timeout"].default
    p.compose("up", "-d", "--no-build", "--pull", "never")
    wait_for(lambda: _running_step(p, "monitor") >= 300, 300, "the monitor past step 300", 0.5)
    before = p.inspect("router")
    at = _running_step(p, "monitor")
    p.compose("stop", "--timeout", "10", "router")
    time.sleep(idle_s + 5)  # past the monitor's idle timeout: the outage must not end the run
    p.compose("start", "router")
    after = p.inspect("router")
    assert after["State"]["StartedAt"] != before["State"]["StartedAt"]
    addresses = [
        {n: v["IPAddress"] for n, v in info["NetworkSettings"]["Networks"].items()}
        for info in (before, after)
    ]
    _all_exit_0(p, [*AGENTS, "monitor"], 600)
    out = tmp_path / "results-run"
    p.compose("cp", "monitor:/results/run", str(out))
    summary = json.loads((out / "summary.json").read_text())
    print(f"\nrouter stopped at monitor step {at}: addresses {addresses[0]} -> {addresses[1]}")
    assert at < steps - 500, "the router stopped after the run had all but ended"
    assert summary["complete"] is True, summary["network"]
    assert summary["network"]["per_agent"]["lost"] == [0, 0, 0, 0]  # it paused and resumed
    got = trace(out, steps=steps)
    sim = simulate(paper(f"run.steps={steps}"), trials=1, steps=steps, seed=seed)
    np.testing.assert_allclose(got["x"], sim.x[:, 0], atol=1e-9, rtol=0)
    np.testing.assert_allclose(got["r_hat"], sim.r_hat[:, 0], atol=1e-9, rtol=0)
    said = p.compose("logs", "monitor", check=False)
    assert "incomplete run" not in said.stdout + said.stderr
    p.compose("down", "-v", "--timeout", "10")
    assert p.left_behind() == {"containers": [], "networks": [], "volumes": []}


def test_a_frozen_agent_container_is_unhealthy_and_healthy_again_after_sigcont(
    project: Project,
) -> None:
    """Under the realtime clock: SIGSTOP of agent 3's PID 1 from the host, past the Zenoh lease
    and past its heartbeat's promise.  The engine's health check reports it unhealthy while
    the others stay healthy; after SIGCONT it is healthy again and every agent finishes."""
    p = project
    start_at = time.time() + 45  # every process of a realtime run starts its clock together
    p.env["DAT_RUN_SET"] = json.dumps(
        ["run.steps=3000", "runtime.clock='realtime'", f"runtime.start_at={start_at}"]
    )
    p.compose("up", "-d", "--no-build", "--pull", "never")
    agents = [s for s in SERVICES if s.startswith("agent")]

    def running(service: str) -> bool:
        res = p.engine.podman("exec", p.container(service), "cat", "/tmp/dat-heartbeat.json",
                              check=False)  # fmt: skip
        return res.returncode == 0 and json.loads(res.stdout)["phase"] == "running"

    wait_for(lambda: all(running(s) for s in agents), 300, "every agent's loop running", 1.0)
    pid = _pid1(p, "agent-3")
    os.kill(pid, signal.SIGSTOP)
    try:
        # unhealthy once its promise has passed: the status the engine records says so
        wait_for(lambda: p.health("agent-3") == "unhealthy", 60, "agent 3 unhealthy", 0.5)
        time.sleep(config.load(None, []).runtime.lease_ms / 1000)  # past the Zenoh lease too
        for s in ("agent-0", "agent-1", "agent-2", "router", "monitor"):
            assert p.health(s) == "healthy", s
    finally:
        os.kill(pid, signal.SIGCONT)
    wait_for(lambda: p.health("agent-3") == "healthy", 60, "agent 3 healthy again", 0.5)
    wait_for(lambda: all(_exited(p, s) for s in [*agents, "monitor"]), 600, "the run's end", 2.0)
    for s in [*agents, "monitor"]:
        code = p.inspect(s)["State"]["ExitCode"]
        assert code == 0, f"{s} exited {code}:\n" + p.compose("logs", s, check=False).stdout[-3000:]


def test_what_kube_play_does_with_the_kubernetes_manifests(
    engine: Engine,  # noqa: F811
    runtime_image: str,  # noqa: F811
) -> None:
    """``podman kube play`` on deploy/k8s/ (deploy/README.md says what it can run): it has no
    StatefulSet (agents.yaml is refused) and no Job (monitor.yaml: the results claim becomes a
    volume, no pod runs), and a ConfigMap only with a pod that uses it.  The files stay checked
    by kubernetes-validate (tests/test_deploy.py)."""
    k8s = ROOT / "deploy" / "k8s"
    res = engine.podman("kube", "play", str(k8s / "agents.yaml"), check=False)
    assert res.returncode != 0 and "does not contain any supported kube kind" in res.stderr
    res = engine.podman("kube", "play", str(k8s / "config.yaml"), check=False)
    assert res.returncode != 0 and "ConfigMaps in podman are not a standalone object" in res.stderr
    try:
        res = engine.podman("kube", "play", str(k8s / "monitor.yaml"))
        assert res.stdout.split() == ["Volumes:", "dat-results"]
        assert engine.podman("pod", "ps", "-q").stdout.strip() == ""
    finally:
        engine.podman("kube", "down", str(k8s / "monitor.yaml"), check=False)
        engine.podman("volume", "rm", "--force", "dat-results", check=False)
        engine.podman("network", "rm", "--force", "podman-default-kube-network", check=False)
    assert engine.podman("volume", "ls", "-q").stdout.strip() == ""


_PROBE = """
import socket, sys
s = socket.socket()
s.settimeout(3.0)
try:
    s.connect((sys.argv[1], 8000))
except OSError as err:
    print(f"no connection: {type(err).__name__}")
else:
    print("connected")
"""


def test_two_sites_joined_by_the_router(
    project: Project,
    runtime_image: str,  # noqa: F811
    tmp_path: Path,
) -> None:
    """deploy/compose.sites.yaml: site A (agents 0, 1) and site B (agents 2, 3, the monitor) on
    two bridge networks, the router on both.  A container of site A cannot open a TCP connection
    to one of site B (one of site B can, the control), and the run, every message between the
    sites through the router, equals the simulator to 1e-9.

    The connections are probed between containers of the test's own on the two networks (a
    listener on site B, a prober on either site), which live as long as the probe needs: the
    agents' containers end with their run."""
    p, steps, seed = project, 1500, 9
    p.files = (COMPOSE, ROOT / "deploy" / "compose.sites.yaml")
    p.env["DAT_RUN_SET"] = json.dumps([f"run.steps={steps}", f"run.seed={seed}"])
    p.compose("up", "-d", "--no-build", "--pull", "never")
    site_a, site_b = f"{p.name}_site-a", f"{p.name}_site-b"
    assert sorted(p.inspect("router")["NetworkSettings"]["Networks"]) == [site_a, site_b]
    for service, site in [("agent-0", site_a), ("agent-1", site_a), ("agent-2", site_b),
                          ("agent-3", site_b), ("monitor", site_b)]:  # fmt: skip
        assert sorted(p.inspect(service)["NetworkSettings"]["Networks"]) == [site], service
    listener = f"{p.name}-listener"
    python = ["--entrypoint", "python3", runtime_image]
    p.engine.podman("run", "-d", "--rm", "--name", listener, "--network", site_b, *python,
                    "-m", "http.server", "8000")  # fmt: skip
    try:
        nets = json.loads(
            p.engine.podman(
                "inspect", "--format", "{{json .NetworkSettings.Networks}}", listener
            ).stdout
        )
        ip_b = nets[site_b]["IPAddress"]

        def probe(site: str) -> str:
            res = p.engine.podman("run", "--rm", "--network", site, *python, "-c", _PROBE, ip_b)
            return res.stdout.strip()

        wait_for(lambda: probe(site_b) == "connected", 60, "site B's control connection")
        assert probe(site_a).startswith("no connection")
    finally:
        p.engine.podman("rm", "--force", "--time", "0", listener, check=False)
    agents = [s for s in SERVICES if s.startswith("agent")]
    wait_for(lambda: all(_exited(p, s) for s in [*agents, "monitor"]), 900, "the run's end", 2.0)
    for s in [*agents, "monitor"]:
        code = p.inspect(s)["State"]["ExitCode"]
        assert code == 0, f"{s} exited {code}:\n" + p.compose("logs", s, check=False).stdout[-3000:]
    out = tmp_path / "results-run"
    p.compose("cp", "monitor:/results/run", str(out))
    got = trace(out, steps=steps)
    sim = simulate(paper(f"run.steps={steps}"), trials=1, steps=steps, seed=seed)
    np.testing.assert_allclose(got["x"], sim.x[:, 0], atol=1e-9, rtol=0)
    p.compose("down", "-v", "--timeout", "10")
    assert p.left_behind() == {"containers": [], "networks": [], "volumes": []}


def _lost_by_step(
    journal: Path, neighbours: dict[int, list[int]]
) -> dict[tuple[int, int], list[tuple[int, int]]]:
    """From the monitor's journal: per link (receiver i, sender j) of the agents in
    ``neighbours`` (i → its neighbours in increasing order), the messages it lost, as (first step
    of the telemetry batch that counted them, how many), from the running counters each batch
    carries after its records (docs/wire-format.md)."""
    data = journal.read_bytes()
    records = journal_file.read(journal, data[8:40])  # the header's digest: this run's own
    batches: dict[int, dict[int, np.ndarray]] = {i: {} for i in neighbours}
    for rec in records:
        if rec.agent in neighbours and rec.payload:
            head = np.frombuffer(bytes(rec.payload[: codec.HEADER_SIZE]), codec.HEADER_DTYPE)[0]
            values = np.frombuffer(bytes(rec.payload), "<f8", offset=codec.HEADER_SIZE)
            batches[rec.agent][int(head["step"])] = values[-3 * len(neighbours[rec.agent]) :]
    out: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for i, nbs in neighbours.items():
        before = np.zeros(3 * len(nbs))
        out.update({(i, j): [] for j in nbs})
        for first in sorted(batches[i]):
            links = batches[i][first]
            for k, j in enumerate(nbs):
                if (n := int(links[3 * k + 2] - before[3 * k + 2])) > 0:
                    out[(i, j)].append((first, n))
            before = links
    return out


def _said(res: subprocess.CompletedProcess[str]) -> list[str]:
    """The container's own stderr lines (podman's log lines, ``time=…``, left out)."""
    return [line for line in res.stderr.splitlines() if line and not line.startswith("time=")]


@pytest.mark.parametrize("case", ["unset DAT_ID", "unresolvable router", "unwritable results"])
def test_bad_input_in_a_container_is_one_line_and_status_2(
    engine: Engine,  # noqa: F811
    runtime_image: str,  # noqa: F811
    tmp_path: Path,
    case: str,
) -> None:
    client = ["-e", "DAT_ZENOH_MODE=client", "-e", "DAT_CONNECT=tcp/router.invalid:7447",
              "-e", "DAT_SET=runtime.ready_timeout_s=3"]  # fmt: skip
    if case == "unset DAT_ID":
        argv, expect = ["agent"], "error: agent id: give --id or DAT_ID"
    elif case == "unresolvable router":
        argv = [*client, "-e", "DAT_ID=0", runtime_image, "agent"]
        expect = "error: agent 0: opening the Zenoh session failed (connect endpoints: "
        expect += "tcp/router.invalid:7447)"
    else:
        results = tmp_path / "results"  # owned by root, not writable by the image's uid 10001
        results.mkdir(mode=0o755)
        argv = ["-v", f"{results}:/results", "-e", "DAT_OUT=/results/run", *client,
                runtime_image, "monitor"]  # fmt: skip
        expect = "error: --out /results/run: cannot write there"
    if argv[0] == "agent":
        argv = [runtime_image, *argv]
    res = engine.podman("run", "--rm", *argv, check=False, timeout=300)
    lines = _said(res)
    assert res.returncode == 2, res.stderr
    assert len([line for line in lines if line.startswith("error:")]) == 1, lines
    assert lines[-1].startswith(expect), lines
    assert "Traceback" not in res.stderr


def test_the_router_cut_from_site_b_mid_run_counts_the_outage_as_lost_on_its_links(
    project: Project, tmp_path: Path
) -> None:
    """The two sites under the realtime clock: ``docker network disconnect`` of the router from
    site B for a few seconds mid-run, then ``docker network connect`` again (with its service
    name, as compose had attached it).  Site B's clients (agents 2, 3, the monitor) lose the
    router; the run finishes with every step of telemetry (the monitor recovers what the cut
    held back from the agents' caches).

    How many messages: a link with an end on site B (1 ↔ 2, 2 ↔ 3) carries nothing while the
    cut lasts, so it loses at least the cut's steps; and no more than until its clients are
    back: the cut, plus the router's lease (a site-B client learns of the silent cut only then,
    and the router its dead sessions), plus one connection attempt that was under way when the
    cut healed (Zenoh's ``transport/unicast/open_timeout``) and the longest retry back-off.
    Site A's link (0 ↔ 1) does not cross the cut and loses nothing: no message, and none of its
    agents' messages comes late.  The one way the cut could reach it: a message of a sender whose
    messages also go to site B (agent 1's predictions, both agents' telemetry) waits on the
    router's receiving thread while a dead session's queue is full.  Such a wait ends only when
    Zenoh closes that session, after the router's ``block.wait_before_close``
    (``router.block_wait_us``; the session's lease cannot end it sooner), and Zenoh logs that
    close (``RUST_LOG=error``, which compose.yaml sets).  The paper example sends a few KB per
    second to each site-B session, far less than fills a socket's send buffer and a queue batch
    within a lease, so the router's log shows no such close.  Nor does anything else make a site-A
    message miss its step's deadline: each agent makes its first step's tables before the common
    start (agent_process), so no step costs more than any other, and the test looks into no
    container while the run goes (a ``podman exec`` costs the host more CPU than a step of every
    agent).  The steps at which each link lost are read from the monitor's journal (each
    telemetry batch carries its agent's running per-link counters), and said if any is lost."""
    p, steps, period_ms, cut_s = project, 300, 100, 4.0
    p.files = (COMPOSE, ROOT / "deploy" / "compose.sites.yaml")
    run_set = _realtime(steps, period_ms, lead_s=60.0)
    start_at = float(next(v for v in run_set if v.startswith("runtime.start_at=")).split("=")[1])
    p.env["DAT_RUN_SET"] = json.dumps(run_set)
    p.compose("up", "-d", "--no-build", "--pull", "never")
    site_b, router = f"{p.name}_site-b", p.container("router")
    # the cut comes at step 80 of the common clock, and nothing looks into the containers while
    # the run goes: a `podman exec` costs the host more CPU than a step of every agent
    time.sleep(max(0.0, start_at + 80 * period_ms / 1000 - time.time()))
    cut_step = math.floor((time.time() - start_at) / (period_ms / 1000))  # the clock's step
    run(p.docker, "network", "disconnect", site_b, router, env=p.env)
    cut = time.monotonic()  # from here until the connect below, site B cannot reach the router
    try:
        time.sleep(cut_s)
    finally:
        healed = time.monotonic()
        run(p.docker, "network", "connect", "--alias", "router", site_b, router, env=p.env)
    time.sleep(max(0.0, start_at + steps * period_ms / 1000 - time.time()))  # the run's last step
    _all_exit_0(p, [*AGENTS, "monitor"], 600)
    for s in AGENTS:  # each started before the common start: every step of the run was its own
        said = p.compose("logs", s, check=False)
        assert "joining it under way" not in said.stdout + said.stderr, s
    out = tmp_path / "results-run"
    p.compose("cp", "monitor:/results/run", str(out))
    summary = json.loads((out / "summary.json").read_text())
    net = summary["network"]
    lost = {(e["receiver"], e["sender"]): e["lost"] for e in net["per_link"]}
    period = period_ms / 1000
    lease_s = config.load(None, []).runtime.lease_ms / 1000
    open_s = json.loads(zenoh.Config().get_json("transport/unicast/open_timeout")) / 1000
    retry_max_s = inspect.signature(make_config).parameters["retry_period_ms"].default[1] / 1000
    low = math.floor((healed - cut) / period) - 3
    high = math.ceil((healed - cut + lease_s + open_s + retry_max_s) / period) + 3
    said = p.compose("logs", "router", check=False)
    closed = (said.stdout + said.stderr).count(UNRESPONSIVE)
    when = _lost_by_step(out / "telemetry.journal", {0: [1], 1: [0, 2]})
    late = net["per_agent"]["late"]
    print(
        f"\ncut for {healed - cut:.1f} s from step {cut_step}: site B links {low}..{high}; "
        f"sessions the router closed for a full queue: {closed}; lost {lost}; site A's (step, "
        f"lost) {when[(0, 1)]}, {when[(1, 0)]}; late per agent {late}"
    )
    assert net["missing_telemetry"] == 0 and summary["complete"] is True
    assert closed == 0, said.stdout[-3000:]
    assert lost[(0, 1)] == lost[(1, 0)] == 0, (lost, when, late)
    assert late[0] == late[1] == 0, (late, when)
    for link in [(1, 2), (2, 1), (2, 3), (3, 2)]:
        assert low <= lost[link] <= high, (link, lost)
    assert net["per_agent"]["invalid"] == [0, 0, 0, 0]
    for i, degree in enumerate((1, 2, 2, 1)):  # every step each neighbour's message is counted
        assert net["per_agent"]["received"][i] + net["per_agent"]["lost"][i] == degree * steps
    p.compose("down", "-v", "--timeout", "10")
    assert p.left_behind() == {"containers": [], "networks": [], "volumes": []}
