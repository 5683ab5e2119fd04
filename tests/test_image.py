"""The Dockerfile's images, really built offline (tests/containers.py), and really run.

The images' root filesystems (``buildah mount``) are run with ``chroot`` as the image's user, with
its environment: ``dat-runtime --version``, and a router and four agents inside a network
namespace made for the test, agent 0 as PID 1 of its own PID namespace as in a container, while
the image's own HEALTHCHECK command is run against them.  The runtime image holds the base
dependencies only, so the agents and the router here start without the simulator's and the
dashboard's packages.  The full image runs deploy/compose.dashboard.yaml's web viewer.
(tests/test_compose.py runs the same image under the container engine.)
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.containers import (  # noqa: F401  (fixtures)
    BASE_IMAGE,
    ROOT,
    Engine,
    compose_binary,
    engine,
    full_image,
    run,
    runtime_image,
)

UID = "10001:10001"
ABOVE_BASE_MB = 250  # the runtime image's layers above its base, at most (deploy/README.md)

pytestmark = pytest.mark.slow
_run = run


@dataclass
class Built:
    rootfs: Path  # the image's root filesystem, mounted
    config: dict  # the image's Docker config (Entrypoint, Env, User, Healthcheck, ...)
    size_mb: float
    base_mb: float

    def env(self, **extra: str) -> list[str]:
        """``env -i`` arguments: the image's environment plus ``extra``."""
        pairs = dict(e.split("=", 1) for e in self.config["Env"])
        pairs.setdefault("HOME", "/home/dat")
        return ["env", "-i", *(f"{k}={v}" for k, v in (pairs | extra).items())]

    def chroot(self, *argv: str, **extra: str) -> list[str]:
        """Run ``argv`` in the image as its user, with its environment."""
        user = f"--userspec={self.config['User']}"
        return ["chroot", user, str(self.rootfs), *self.env(**extra), *argv]


def _mounted(engine: Engine, image: str) -> Iterator[Built]:  # noqa: F811
    container = engine.buildah("from", "--pull-never", image).stdout.strip()
    try:
        rootfs = Path(engine.buildah("mount", container).stdout.strip())
        yield Built(rootfs, engine.config(image), engine.size_mb(image), engine.size_mb(BASE_IMAGE))
    finally:
        engine.buildah("umount", container, check=False)
        engine.buildah("rm", container, check=False)


@pytest.fixture(scope="module")
def built(engine: Engine, runtime_image: str) -> Iterator[Built]:  # noqa: F811
    yield from _mounted(engine, runtime_image)


@pytest.fixture(scope="module")
def built_full(engine: Engine, full_image: str) -> Iterator[Built]:  # noqa: F811
    yield from _mounted(engine, full_image)


def test_the_image_is_what_the_dockerfile_says(built: Built, engine: Engine, capsys) -> None:  # noqa: F811
    c = built.config
    assert c["Entrypoint"] == ["dat-runtime"]
    assert c["User"] == UID  # not root
    assert c["Healthcheck"]["Test"] == ["CMD", "python3", "-m", "dat_runtime.runtime.health"]
    assert any(e.startswith("DAT_HEARTBEAT=") for e in c["Env"])
    # built on the local debootstrap base: Debian 12 with its own python3
    assert (built.rootfs / "etc/debian_version").read_text().startswith("12.")
    assert (built.rootfs / "opt/dat/bin/dat-runtime").is_file()
    assert not (built.rootfs / "src").exists()  # the build stage's sources stay behind
    above = built.size_mb - built.base_mb
    assert above <= ABOVE_BASE_MB, f"the runtime image is {above:.0f} MB above its base"
    with capsys.disabled():
        print(
            f"\n[image] runtime image {built.size_mb:.0f} MB, {above:.0f} MB above the "
            f"{built.base_mb:.0f} MB debootstrap base (built in "
            f"{engine.build_s.get('runtime', 0):.0f} s this session)"
        )


def test_the_runtime_image_has_only_the_base_dependencies(built: Built) -> None:
    """The lean roles start without the simulator's and the dashboard's packages: none of them
    is in the runtime image (the agents and the router below run from it, the monitor too in
    tests/test_compose.py)."""
    probe = "import importlib.util as u; print([m for m in {mods} if u.find_spec(m)])"
    heavy = ["scipy", "numba", "llvmlite", "rerun", "matplotlib", "filterpy", "pip"]
    res = _run(*built.chroot("python3", "-c", probe.format(mods=heavy)), timeout=120)
    assert res.stdout.strip() == "[]"
    base = ["numpy", "pyarrow.parquet", "zenoh", "cryptography", "pydantic_settings", "typer"]
    res = _run(*built.chroot("python3", "-c", "import " + ", ".join(base)), timeout=120)
    for role in ("agent", "monitor", "router", "health", "security"):
        res = _run(*built.chroot("dat-runtime", role, "--help"), timeout=120)
        assert "Usage" in res.stdout, res.stdout


def test_version_runs_in_the_image(built: Built) -> None:
    res = _run(*built.chroot(*built.config["Entrypoint"], "--version"), timeout=120)
    assert res.stdout.strip() == "dat-runtime 0.1.0"


def test_the_full_image_has_everything(built_full: Built, capsys) -> None:
    res = _run(*built_full.chroot("dat-runtime", "--version"), timeout=120)
    assert res.stdout.strip() == "dat-runtime 0.1.0"
    # deploy/compose.dashboard.yaml's web viewer runs the rerun binary that ships in the image
    res = _run(*built_full.chroot("rerun", "--version"), timeout=120)
    assert res.stdout.startswith("rerun-cli 0.41"), res.stdout
    res = _run(
        *built_full.chroot("python3", "-c", "import scipy, numba, matplotlib, filterpy, rerun"),
        timeout=300,
    )
    with capsys.disabled():
        print(f"\n[image] full image {built_full.size_mb:.0f} MB")


def _in_container(built: Built, netns: str, argv: list[str], **env: str) -> subprocess.Popen:
    """``argv`` in the image as PID 1 of a new PID and mount namespace, inside ``netns``."""
    script = (
        'root="$0"; mount -t proc proc "$root/proc" && mount --rbind /dev "$root/dev" && exec "$@"'
    )
    enter = ["ip", "netns", "exec", netns, "unshare", "--pid", "--fork", "--kill-child", "--mount"]
    return subprocess.Popen(
        [*enter, "sh", "-c", script, str(built.rootfs), *built.chroot(*argv, **env)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _pid1_of(p: subprocess.Popen, timeout: float = 10) -> int:
    """The host PID of the PID namespace's first process (the unshare process's child)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        # ip netns exec execs unshare, which forks the namespace's PID 1
        path = Path(f"/proc/{p.pid}/task/{p.pid}/children")
        kids = path.read_text().split() if path.exists() else []
        if kids:
            return int(kids[0])
        time.sleep(0.05)
    raise AssertionError("no PID 1 appeared")


def test_healthcheck_and_sigterm_in_the_image(built: Built) -> None:
    netns = f"dat-image-{os.getpid()}"
    health = [*built.config["Healthcheck"]["Test"][1:]]  # the image's own HEALTHCHECK command
    heartbeat = built.rootfs / "tmp" / "dat-heartbeat.json"  # the image's DAT_HEARTBEAT
    procs: list[subprocess.Popen] = []
    _run("ip", "netns", "add", netns)
    try:
        _run("ip", "-n", netns, "link", "set", "lo", "up")
        res = subprocess.run(built.chroot(*health), capture_output=True, text=True, timeout=60)
        assert res.returncode == 1 and "no heartbeat yet" in res.stderr  # nothing runs yet
        common = {
            "DAT_ZENOH_MODE": "client",
            "DAT_CONNECT": "tcp/127.0.0.1:7447",
            "DAT_SET": '["run.steps=1000000", "runtime.timeout_s=1.0"]',
            "DAT_HEARTBEAT_S": "0.2",
        }
        # agents first, the router last: the start order does not matter
        agent0 = _in_container(built, netns, ["dat-runtime", "agent"], DAT_ID="0", **common)
        procs.append(agent0)
        for i in (1, 2, 3):
            hb = f"/tmp/agent-{i}.json"
            procs.append(
                _in_container(
                    built, netns, ["dat-runtime", "agent"], DAT_ID=str(i), DAT_HEARTBEAT=hb,
                    **common,
                )
            )  # fmt: skip
        time.sleep(2.0)
        procs.append(
            _in_container(
                built,
                netns,
                ["dat-runtime", "router"],
                DAT_LISTEN="tcp/127.0.0.1:7447",
                DAT_HEARTBEAT="/tmp/router.json",
            )
        )

        def running_step() -> int:
            try:
                data = json.loads(heartbeat.read_text())
            except (OSError, ValueError):
                return -1
            return data["step"] if data["phase"] == "running" else -1

        end = time.monotonic() + 120
        while running_step() < 50:
            assert time.monotonic() < end, "agent 0 never got its loop going: " + "".join(
                p.stderr.read() for p in procs if p.poll() is not None
            )
            time.sleep(0.2)
        assert json.loads(heartbeat.read_text())["pid"] == 1  # the entry point is PID 1
        res = subprocess.run(built.chroot(*health), capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        assert res.stdout.startswith("healthy: agent 0 running at step")

        pid1 = _pid1_of(agent0)
        os.kill(pid1, signal.SIGSTOP)  # alive, but its loop no longer advances
        try:
            promised = json.loads(heartbeat.read_text())["fresh_until"]
            time.sleep(max(0.0, promised - time.time()) + 0.5)
            res = subprocess.run(built.chroot(*health), capture_output=True, text=True, timeout=60)
            assert res.returncode == 1 and "agent 0 is stuck" in res.stderr
        finally:
            os.kill(pid1, signal.SIGCONT)

        os.kill(pid1, signal.SIGTERM)  # what `docker stop` sends to PID 1
        assert agent0.wait(timeout=20) == 143
    finally:
        for p in procs:
            if p.poll() is None:
                try:
                    os.kill(_pid1_of(p, timeout=1), signal.SIGTERM)
                except (AssertionError, ProcessLookupError):
                    p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        subprocess.run(["ip", "netns", "del", netns], capture_output=True)
    assert "Traceback" not in agent0.stderr.read()


def _compose_viewer_command() -> list[str]:
    """The viewer service's entry point and command, as Compose reads the dashboard override."""
    binary = compose_binary()
    if binary is None:
        pytest.fail("compose-go is not installed (the deploy extra): cannot read the compose file")
    files = ["-f", str(ROOT / "deploy" / "compose.yaml")]
    files += ["-f", str(ROOT / "deploy" / "compose.dashboard.yaml")]
    res = _run(binary, *files, "config", "--format", "json")
    viewer = json.loads(res.stdout)["services"]["viewer"]
    # `config` prints a literal $ escaped, as $$; Compose hands the container a single $
    return [arg.replace("$$", "$") for arg in (*viewer["entrypoint"], *viewer["command"])]


PROBE = """
import socket, sys, time, urllib.request
end = time.monotonic() + 60
for port in (9090, 9876):
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            if time.monotonic() > end:
                sys.exit(f"nothing listens on {port}")
            time.sleep(0.2)
page = urllib.request.urlopen("http://127.0.0.1:9090/", timeout=10).read().decode()
print(page[:4000])
"""


def test_the_compose_web_viewer_serves_from_the_image(built_full: Built) -> None:
    """deploy/compose.dashboard.yaml's viewer service, run from the full image: Rerun's web
    viewer answers on 9090, its gRPC proxy listens on 9876, and SIGTERM to its PID 1 ends it."""
    argv = _compose_viewer_command()
    netns = f"dat-viewer-{os.getpid()}"
    _run("ip", "netns", "add", netns)
    viewer = None
    try:
        _run("ip", "-n", netns, "link", "set", "lo", "up")
        viewer = _in_container(built_full, netns, argv)
        probe = subprocess.run(
            ["ip", "netns", "exec", netns, sys.executable, "-c", PROBE],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert probe.returncode == 0, probe.stderr + (
            viewer.stderr.read() if viewer.poll() is not None else ""
        )
        assert "<html" in probe.stdout.lower() and "rerun" in probe.stdout.lower()
        os.kill(_pid1_of(viewer), signal.SIGTERM)  # `docker compose stop`
        assert viewer.wait(timeout=10) == 143
    finally:
        if viewer is not None and viewer.poll() is None:
            viewer.kill()
            viewer.wait()
        subprocess.run(["ip", "netns", "del", netns], capture_output=True)
