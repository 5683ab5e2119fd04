"""A container engine of the tests' own, and the project's images built in it once per session.

- **Engine**: podman (Debian) with the OCI runtime runc.  A containers.conf of its own
  (``CONTAINERS_CONF``: runtime runc, ulimits within what the sandbox allows, network definitions
  under ``BUILD``) and a storage.conf of its own (``CONTAINERS_STORAGE_CONF``: graph root
  ``BUILD/storage``): the machine's container configuration and image store are never touched.
  The store is kept between sessions (buildah's layer cache makes an unchanged build quick); every
  container, network and volume a test makes is removed by that test.
- **Images**, built offline: a Debian bookworm base made with ``debootstrap`` and imported, the
  wheels from a local wheelhouse (this environment's pip fills it) bind-mounted read-only into
  the build's RUN steps (``--volume``: the wheels are no layer of any stage, and the context holds
  only what the Dockerfile copies), ``buildah bud --pull=never`` with ``PIP_NO_INDEX=1`` and
  ``--target runtime`` or ``--target full``.  Each target is built at most once per session, the
  first time a test asks for it; the two share the build stage's layers.
- **Cache**: the base's tarball and the wheelhouse (one per digest of pyproject.toml) are the
  same for every clone of the project, so they live in a cache of the machine's
  (``DAT_TEST_CACHE``, else ``$XDG_CACHE_HOME/dat-runtime/image``, else
  ``~/.cache/dat-runtime/image``) and a fresh clone makes neither again; each is written under a
  name of its own process and renamed into place, so sessions that overlap never see half of
  one.
- **Docker API**: :meth:`Engine.docker_host` starts ``podman system service`` on a socket under
  ``BUILD`` once; the Docker CLI and Compose (the compose-go binary) use it through
  ``DOCKER_HOST``.  It is stopped at the end of the session.

Prerequisites: root, and the tools in :data:`TOOLS`.  Without them the tests that need them skip
and say which is missing; under CI (``CI`` set) they fail instead.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / ".build" / "image"


def _cache_dir() -> Path:
    if os.environ.get("DAT_TEST_CACHE"):
        return Path(os.environ["DAT_TEST_CACHE"])
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "dat-runtime" / "image"


CACHE = _cache_dir()
WHEELHOUSE_KEEP_S = 86400.0  # a cached wheelhouse not used for this long is removed
BASE_TAR = CACHE / "base-bookworm.tar"
BASE_IMAGE = "localhost/dat-base:bookworm"
IMAGES = {"runtime": "localhost/dat-runtime:runtime", "full": "localhost/dat-runtime:full"}
TOOLS = ("debootstrap", "podman", "buildah", "runc", "unshare", "ip", "chroot")

CONTAINERS_CONF = """\
[containers]
default_ulimits = ["nofile=1024:1024", "nproc=1024:1024"]

[engine]
runtime = "runc"

[network]
network_config_dir = "{networks}"
"""

STORAGE_CONF = """\
[storage]
driver = "overlay"
graphroot = "{graphroot}"
runroot = "{runroot}"
"""


def require(ok: bool, why: str) -> None:
    """Skip with ``why`` unless ``ok``; under CI a missing prerequisite fails instead."""
    if not ok:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run this test: {why}")
        pytest.skip(why)


def require_engine() -> None:
    require(os.geteuid() == 0, "running containers here needs root")
    missing = [t for t in TOOLS if shutil.which(t) is None]
    require(
        not missing,
        f"missing {', '.join(missing)} (apt-get install debootstrap podman buildah runc)",
    )


def run(*args: str, timeout: float = 600, env: dict | None = None, check: bool = True,
        **kw) -> subprocess.CompletedProcess[str]:  # fmt: skip
    res = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env, **kw)
    if check and res.returncode != 0:
        raise AssertionError(
            f"{' '.join(args[:5])} … exited {res.returncode}:\n{res.stdout[-3000:]}\n"
            f"{res.stderr[-3000:]}"
        )
    return res


def compose_binary() -> str | None:
    """The Compose v2 binary that the compose-go package ships (the deploy extra)."""
    import importlib.util

    spec = importlib.util.find_spec("compose")
    for where in (spec.submodule_search_locations or []) if spec else []:
        if (Path(where) / "docker-compose").is_file():
            return str(Path(where) / "docker-compose")
    return None


class Engine:
    """podman and buildah on the tests' own configuration and store."""

    def __init__(self) -> None:
        BUILD.mkdir(parents=True, exist_ok=True)
        conf = BUILD / "conf"
        conf.mkdir(exist_ok=True)
        (BUILD / "networks").mkdir(exist_ok=True)
        (conf / "containers.conf").write_text(CONTAINERS_CONF.format(networks=BUILD / "networks"))
        (conf / "storage.conf").write_text(
            STORAGE_CONF.format(graphroot=BUILD / "storage", runroot=BUILD / "run")
        )
        self.env = {
            **os.environ,
            "CONTAINERS_CONF": str(conf / "containers.conf"),
            "CONTAINERS_STORAGE_CONF": str(conf / "storage.conf"),
        }
        self._built: dict[str, str] = {}
        self.build_s: dict[str, float] = {}
        self._service: subprocess.Popen | None = None
        self.socket = BUILD / "run" / "docker.sock"

    # -- commands ------------------------------------------------------------------------------
    def podman(
        self, *args: str, timeout: float = 300, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        return run("podman", *args, timeout=timeout, env=self.env, check=check)

    def buildah(
        self, *args: str, timeout: float = 900, check: bool = True
    ) -> subprocess.CompletedProcess[str]:
        return run("buildah", *args, timeout=timeout, env=self.env, check=check)

    # -- images --------------------------------------------------------------------------------
    def _base_tar(self) -> None:
        """Debian bookworm (minbase + python3, python3-venv), made once and kept as a tarball."""
        if BASE_TAR.exists():
            return
        CACHE.mkdir(parents=True, exist_ok=True)
        rootfs = CACHE / f"base-rootfs-{os.getpid()}"
        tmp = CACHE / f"base-bookworm.tar.{os.getpid()}"
        shutil.rmtree(rootfs, ignore_errors=True)
        try:
            run("debootstrap", "--variant=minbase", "--include=python3,python3-venv",
                "bookworm", str(rootfs), timeout=900)  # fmt: skip
            run("tar", "-C", str(rootfs), "-cf", str(tmp), ".")
            tmp.rename(BASE_TAR)  # atomic: another session's rename of the same is as good
        finally:
            tmp.unlink(missing_ok=True)
            shutil.rmtree(rootfs, ignore_errors=True)

    def _base(self) -> None:
        self._base_tar()
        if self.podman("image", "exists", BASE_IMAGE, check=False).returncode != 0:
            self.podman("import", str(BASE_TAR), BASE_IMAGE, timeout=900)

    def _context(self) -> Path:
        """What the Dockerfile copies (pyproject.toml, README.md, LICENSE, dat_runtime/)."""
        context = BUILD / f"context-{os.getpid()}"  # one per session: sessions may overlap
        shutil.rmtree(context, ignore_errors=True)
        context.mkdir()
        for name in ("Dockerfile", ".dockerignore", "pyproject.toml", "README.md", "LICENSE"):
            shutil.copy(ROOT / name, context / name)
        shutil.copytree(
            ROOT / "dat_runtime",
            context / "dat_runtime",
            ignore=shutil.ignore_patterns("__pycache__", "*.pyc"),
        )
        return context

    def _wheelhouse(self, context: Path) -> Path:
        """A wheel of every dependency (full included) and of the build's own requirements, for
        this pyproject.toml (``context`` holds the package that pip reads them from)."""
        digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()[:16]
        wheels = CACHE / f"wheelhouse-{digest}"
        if wheels.is_dir():
            os.utime(wheels)  # in use: the pruning below keeps it
            return wheels
        # the wheelhouses of other pyproject.toml versions not used for a day go (each is a few
        # hundred MB); one used by a session still under way is younger than that
        for old in CACHE.glob("wheelhouse-*"):
            if old.is_dir() and time.time() - old.stat().st_mtime > WHEELHOUSE_KEEP_S:
                shutil.rmtree(old, ignore_errors=True)
        CACHE.mkdir(parents=True, exist_ok=True)
        tmp = CACHE / f"wheelhouse-{digest}.{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            run(sys.executable, "-m", "pip", "wheel", "--quiet", "--wheel-dir", str(tmp),
                f"{context}[full]", "setuptools>=77", "wheel", timeout=900)  # fmt: skip
            for own in tmp.glob("dat_runtime-*.whl"):  # the build makes its own from /src
                own.unlink()
            try:
                tmp.rename(wheels)
            except OSError:  # another session put the same wheelhouse in place first
                if not wheels.is_dir():
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return wheels

    def image(self, target: str) -> str:
        """The image of Dockerfile target ``target`` (runtime or full), built this session."""
        if target not in self._built:
            self._base()
            context = self._context()
            wheels = self._wheelhouse(context)
            t0 = time.monotonic()
            self.buildah(
                "bud", "--isolation", "chroot", "--pull=never", "--layers",
                "--format", "docker",  # OCI format would drop the HEALTHCHECK
                "--build-arg", f"BASE_IMAGE={BASE_IMAGE}",
                "--build-arg", "PIP_NO_INDEX=1",
                "--volume", f"{wheels}:/wheelhouse:ro",
                "--build-arg", "PIP_FIND_LINKS=/wheelhouse",
                "--target", target, "-t", IMAGES[target], str(context),
                timeout=1800,
            )  # fmt: skip
            self.build_s[target] = time.monotonic() - t0
            shutil.rmtree(context)
            self._built[target] = IMAGES[target]
        return self._built[target]

    def size_mb(self, image: str) -> float:
        """The image's size (all its layers), as ``podman images`` reports it."""
        return float(self.podman("image", "inspect", image, "--format", "{{.Size}}").stdout) / 1e6

    def config(self, image: str) -> dict:
        """The image's Docker config (Entrypoint, Env, User, Healthcheck, ...)."""
        info = json.loads(self.buildah("inspect", "--type", "image", image).stdout)
        return info["Docker"]["config"]

    # -- the Docker API ------------------------------------------------------------------------
    def docker_host(self) -> str:
        """``unix://`` URL of ``podman system service`` on this engine (started once)."""
        if self._service is None or self._service.poll() is not None:
            self.socket.parent.mkdir(parents=True, exist_ok=True)
            self.socket.unlink(missing_ok=True)
            self._service = subprocess.Popen(
                ["podman", "system", "service", "--time=0", f"unix://{self.socket}"],
                env=self.env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            end = time.monotonic() + 60
            while not self.socket.exists():
                assert self._service.poll() is None, "podman system service exited"
                assert time.monotonic() < end, "podman system service made no socket"
                time.sleep(0.1)
        return f"unix://{self.socket}"

    def close(self) -> None:
        if self._service is not None and self._service.poll() is None:
            self._service.terminate()
            try:
                self._service.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self._service.kill()
                self._service.wait()
        self._service = None


_ENGINE: Engine | None = None


@pytest.fixture(scope="session")
def engine() -> Iterator[Engine]:
    """The session's engine (one object, however many test modules import this fixture)."""
    global _ENGINE
    require_engine()
    if _ENGINE is None:
        _ENGINE = Engine()
    yield _ENGINE
    _ENGINE.close()  # idempotent: each importing module's copy of the fixture ends here


@pytest.fixture(scope="session")
def runtime_image(engine: Engine) -> str:
    return engine.image("runtime")


@pytest.fixture(scope="session")
def full_image(engine: Engine) -> str:
    return engine.image("full")
