"""The Dockerfile, really built, offline, from a base image made here, and the image really run.

There is no container engine to run images on these machines, so:

1. the base image is made locally: ``debootstrap`` (Debian bookworm, minbase, with python3 and its
   venv module), imported with ``podman import``;
2. the wheels the project needs are put in a local wheelhouse in the build context (by this
   environment's pip, from the package index), and ``buildah bud`` builds the Dockerfile with
   ``BASE_IMAGE`` pointing at the local base and pip told to use the wheelhouse only
   (``PIP_NO_INDEX=1``): the build itself downloads nothing;
3. the built image's root filesystem (``buildah mount``) is run with ``chroot`` as the image's
   user, with its environment: ``dat-runtime --version``, and a router and four agents inside a
   network namespace made for the test, agent 0 as PID 1 of its own PID namespace as in a
   container, while the image's own HEALTHCHECK command is run against them.

Everything is kept under ``.build/image/`` in the clone (the debootstrap tarball stays there for
the next run; the container storage is removed at the end).  Root, debootstrap, podman, buildah,
unshare and ip are needed (.ci/run installs the Debian packages); without them the module is
skipped and says which is missing.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / ".build" / "image"
BASE_TAR = BUILD / "base-bookworm.tar"
BASE_IMAGE = "localhost/dat-base:bookworm"
IMAGE = "localhost/dat-runtime:test"
TOOLS = ("debootstrap", "podman", "buildah", "unshare", "ip", "chroot")
UID = "10001:10001"

_missing = [t for t in TOOLS if shutil.which(t) is None]
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(os.geteuid() != 0, reason="building and chrooting an image needs root"),
    pytest.mark.skipif(
        bool(_missing),
        reason=f"missing {', '.join(_missing)} (apt-get install debootstrap podman buildah)",
    ),
]


def _run(*args: str, timeout: float = 600, **kw) -> subprocess.CompletedProcess[str]:
    res = subprocess.run(args, capture_output=True, text=True, timeout=timeout, **kw)
    if res.returncode != 0:
        raise AssertionError(
            f"{' '.join(args[:4])} … exited {res.returncode}:\n{res.stdout[-3000:]}\n"
            f"{res.stderr[-3000:]}"
        )
    return res


@dataclass
class Built:
    rootfs: Path  # the image's root filesystem, mounted
    config: dict  # the image's Docker config (Entrypoint, Env, User, Healthcheck, ...)
    size_mb: float
    build_s: float

    def env(self, **extra: str) -> list[str]:
        """``env -i`` arguments: the image's environment plus ``extra``."""
        pairs = dict(e.split("=", 1) for e in self.config["Env"])
        pairs.setdefault("HOME", "/home/dat")
        return ["env", "-i", *(f"{k}={v}" for k, v in (pairs | extra).items())]

    def chroot(self, *argv: str, **extra: str) -> list[str]:
        """Run ``argv`` in the image as its user, with its environment."""
        user = f"--userspec={self.config['User']}"
        return ["chroot", user, str(self.rootfs), *self.env(**extra), *argv]


def _base_tarball() -> None:
    """Debian bookworm (minbase + python3, python3-venv) as a tarball, made once and kept."""
    if BASE_TAR.exists():
        return
    rootfs = BUILD / "base-rootfs"
    shutil.rmtree(rootfs, ignore_errors=True)
    _run(
        "debootstrap",
        "--variant=minbase",
        "--include=python3,python3-venv",
        "bookworm",
        str(rootfs),
        timeout=900,
    )
    tmp = BASE_TAR.with_suffix(".tmp")
    _run("tar", "-C", str(rootfs), "-cf", str(tmp), ".")
    tmp.rename(BASE_TAR)
    shutil.rmtree(rootfs)


@pytest.fixture(scope="module")
def built() -> Iterator[Built]:
    BUILD.mkdir(parents=True, exist_ok=True)
    storage = BUILD / "storage"
    runroot = BUILD / "run"
    store = ["--root", str(storage), "--runroot", str(runroot), "--storage-driver", "vfs"]
    context = BUILD / "context"
    container = None
    try:
        _base_tarball()
        _run("podman", *store, "import", str(BASE_TAR), BASE_IMAGE)
        # the build context: what the Dockerfile copies, plus the wheelhouse
        shutil.rmtree(context, ignore_errors=True)
        context.mkdir()
        for name in ("Dockerfile", ".dockerignore", "pyproject.toml", "README.md"):
            shutil.copy(ROOT / name, context / name)
        shutil.copytree(
            ROOT / "dat_runtime",
            context / "dat_runtime",
            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"),
        )
        wheels = context / ".wheelhouse"
        _run(
            sys.executable, "-m", "pip", "wheel", "--quiet", "--wheel-dir", str(wheels),
            str(context), "setuptools>=69", "wheel",
            timeout=900,
        )  # fmt: skip
        t0 = time.monotonic()
        _run(
            "buildah", *store, "bud", "--isolation", "chroot", "--pull=never",
            "--format", "docker",  # OCI format would drop the HEALTHCHECK
            "--build-arg", f"BASE_IMAGE={BASE_IMAGE}",
            "--build-arg", "PIP_NO_INDEX=1",
            "--build-arg", "PIP_FIND_LINKS=/src/.wheelhouse",
            "-t", IMAGE, str(context),
            timeout=900,
        )  # fmt: skip
        build_s = time.monotonic() - t0
        shutil.rmtree(context)
        info = json.loads(_run("buildah", *store, "inspect", "--type", "image", IMAGE).stdout)
        images = json.loads(_run("podman", *store, "images", "--format", "json").stdout)
        size = next(i["Size"] for i in images if IMAGE in (i.get("Names") or []))
        container = _run("buildah", *store, "from", "--pull-never", IMAGE).stdout.strip()
        rootfs = Path(_run("buildah", *store, "mount", container).stdout.strip())
        yield Built(rootfs, info["Docker"]["config"], size / 1e6, build_s)
    finally:
        if container is not None:
            subprocess.run(["buildah", *store, "umount", container], capture_output=True)
            subprocess.run(["buildah", *store, "rm", container], capture_output=True)
        subprocess.run(["podman", *store, "rmi", "--all", "--force"], capture_output=True)
        shutil.rmtree(storage, ignore_errors=True)
        shutil.rmtree(runroot, ignore_errors=True)
        shutil.rmtree(context, ignore_errors=True)


def test_the_image_is_what_the_dockerfile_says(built: Built, capsys) -> None:
    c = built.config
    assert c["Entrypoint"] == ["dat-runtime"]
    assert c["User"] == UID  # not root
    assert c["Healthcheck"]["Test"] == ["CMD", "dat-runtime", "health"]
    assert any(e.startswith("DAT_HEARTBEAT=") for e in c["Env"])
    # built on the local debootstrap base: Debian 12 with its own python3
    assert (built.rootfs / "etc/debian_version").read_text().startswith("12.")
    assert (built.rootfs / "opt/dat/bin/dat-runtime").is_file()
    assert not (built.rootfs / "src").exists()  # the build stage's sources stay behind
    with capsys.disabled():
        print(
            f"\n[image] built offline in {built.build_s:.0f} s from a debootstrap base: "
            f"{built.size_mb:.0f} MB"
        )


def test_version_runs_in_the_image(built: Built) -> None:
    res = _run(*built.chroot(*built.config["Entrypoint"], "--version"), timeout=120)
    assert res.stdout.strip() == "dat-runtime 0.1.0"
    # deploy/compose.yaml's web viewer runs the rerun binary that ships in the image
    res = _run(*built.chroot("rerun", "--version"), timeout=120)
    assert res.stdout.startswith("rerun-cli 0.41"), res.stdout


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

        t0 = time.monotonic()
        os.kill(pid1, signal.SIGTERM)  # what `docker stop` sends to PID 1
        assert agent0.wait(timeout=20) == 143
        assert time.monotonic() - t0 < 10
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
    """The viewer service's entry point and command, as Compose reads deploy/compose.yaml."""
    import importlib.util

    spec = importlib.util.find_spec("compose")
    binary = next(
        (
            Path(w) / "docker-compose"
            for w in ((spec.submodule_search_locations or []) if spec else [])
            if (Path(w) / "docker-compose").is_file()
        ),
        None,
    )
    if binary is None:
        pytest.skip("compose-go is not installed (the deploy extra): cannot read the compose file")
    res = _run(
        str(binary), "-f", str(ROOT / "deploy" / "compose.yaml"), "config", "--format", "json"
    )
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


def test_the_compose_web_viewer_serves_from_the_image(built: Built) -> None:
    """deploy/compose.yaml's viewer service, run from the image: Rerun's web viewer answers on
    9090, its gRPC proxy listens on 9876, and SIGTERM to its PID 1 ends it."""
    argv = _compose_viewer_command()
    netns = f"dat-viewer-{os.getpid()}"
    _run("ip", "netns", "add", netns)
    viewer = None
    try:
        _run("ip", "-n", netns, "link", "set", "lo", "up")
        viewer = _in_container(built, netns, argv)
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
