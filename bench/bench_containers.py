"""The paper example's step rate in containers against the same run on the host, in one run.

    sudo python bench/bench_containers.py [--steps T]

Runs ``dat-runtime run`` on the host, then deploy/compose.yaml (router, 4 agents, monitor, each in
its own container from the runtime image) with the same steps and seed, and prints the slowest
agent's step rate of each (as each agent reports it in its closing line) and their ratio.  Also
the image's size and its pull size (its layers gzip-compressed, as a registry sends them).

It uses the container engine of tests/containers.py (podman with runc, a store of its own under
.build/image/, the runtime image built offline there) and removes every container, network and
volume it made.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.containers import Engine, compose_binary  # noqa: E402

_AGENT = re.compile(r"agent (\d+): (\d+) steps at ([\d.]+) steps/s")


def _slowest(text: str) -> float:
    rates = [float(m.group(3)) for m in _AGENT.finditer(text)]
    if len(rates) != 4:
        raise SystemExit(f"expected 4 agents' closing lines, found {len(rates)}:\n{text[-2000:]}")
    return min(rates)


def host_rate(steps: int, seed: int, tmp: Path) -> float:
    res = subprocess.run(
        [sys.executable, "-m", "dat_runtime", "run", "--steps", str(steps), "--seed", str(seed),
         "--out", str(tmp / "host")],
        capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    if res.returncode != 0:
        raise SystemExit(res.stderr)
    return _slowest(res.stdout + res.stderr)


def container_rate(engine: Engine, image: str, steps: int, seed: int, tmp: Path) -> float:
    plugins = tmp / "docker" / "cli-plugins"
    plugins.mkdir(parents=True)
    (plugins / "docker-compose").symlink_to(str(compose_binary()))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {
        **engine.env,
        "DOCKER_HOST": engine.docker_host(),
        "DOCKER_CONFIG": str(tmp / "docker"),
        "DAT_IMAGE": image,
        "DAT_ROUTER_PORT": str(port),
        "DAT_RUN_SET": json.dumps([f"run.steps={steps}", f"run.seed={seed}"]),
    }
    compose = [str(shutil.which("docker")), "compose", "-p", "datbench", "-f",
               str(ROOT / "deploy" / "compose.yaml")]  # fmt: skip
    try:
        subprocess.run([*compose, "up", "-d", "--no-build", "--pull", "never"], env=env,
                       check=True, capture_output=True, timeout=600)  # fmt: skip
        names = [f"datbench-agent-{i}-1" for i in range(4)] + ["datbench-monitor-1"]
        end = time.monotonic() + 1800
        while any(
            engine.podman("inspect", n, "--format", "{{.State.Status}}").stdout.strip() != "exited"
            for n in names
        ):
            if time.monotonic() > end:
                raise SystemExit("the containers' run did not end")
            time.sleep(2)
        logs = "".join(engine.podman("logs", n).stderr + engine.podman("logs", n).stdout
                       for n in names[:4])  # fmt: skip
        return _slowest(logs)
    finally:
        subprocess.run([*compose, "down", "-v", "--timeout", "10"], env=env, capture_output=True,
                       timeout=600)  # fmt: skip


def pull_mb(engine: Engine, image: str, tmp: Path) -> float:
    """The image's layers gzip-compressed (level 6), summed: what a registry pull transfers."""
    archive = tmp / "image.tar"
    engine.podman("save", "--format", "docker-archive", "-o", str(archive), image, timeout=900)
    total = 0
    with archive.open("rb") as f:
        z = zlib.compressobj(6, zlib.DEFLATED, 31)
        while chunk := f.read(1 << 20):
            total += len(z.compress(chunk))
        total += len(z.flush())
    return total / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    engine = Engine()
    try:
        image = engine.image("runtime")
        with tempfile.TemporaryDirectory(prefix="dat-bench-containers-") as d:
            tmp = Path(d)
            host = host_rate(args.steps, args.seed, tmp)
            cont = container_rate(engine, image, args.steps, args.seed, tmp)
            size = engine.size_mb(image)
            pull = pull_mb(engine, image, tmp)
    finally:
        engine.close()
    print(f"paper example, {args.steps} lockstep steps, slowest agent's step rate:")
    print(f"  host        {host:8.0f} steps/s")
    print(f"  containers  {cont:8.0f} steps/s  (each process in its own container, via the router)")
    print(f"  ratio containers / host: {cont / host:.2f}")
    print(f"runtime image: {size:.0f} MB, pull size (layers gzip-compressed) {pull:.0f} MB")


if __name__ == "__main__":
    main()
