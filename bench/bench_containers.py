"""The paper example's step rate in containers against the same run on the host, in one run.

    sudo python bench/bench_containers.py [--steps T] [--repeat R]

Runs ``dat-runtime run`` on the host, then deploy/compose.yaml (router, 4 agents, monitor, each in
its own container from the runtime image) with the same steps and seed, and prints the slowest
agent's step rate of each (as each agent reports it in its closing line) and their ratio; R times
(3 by default), host and containers in turn, with the median of the R ratios: a run of the paper
example lasts a few seconds, and one pair of them moves with whatever else the host does.  Also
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
import statistics
import subprocess
import sys
import tempfile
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
         "--out", str(tmp / "host"), "--overwrite"],
        capture_output=True, text=True, timeout=1800,
    )  # fmt: skip
    if res.returncode != 0:
        raise SystemExit(res.stderr)
    return _slowest(res.stdout + res.stderr)


def container_rate(engine: Engine, image: str, steps: int, seed: int, tmp: Path) -> float:
    plugins = tmp / "docker" / "cli-plugins"
    if not (plugins / "docker-compose").exists():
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
        # one waiting podman, which looks at the containers every 250 ms in-process: an inspect
        # per container every few seconds would cost the host CPU (a podman process each) while
        # the agents run
        res = engine.podman("wait", *names, timeout=1800, check=False)
        if res.returncode != 0:
            raise SystemExit(f"podman wait: {res.stderr}")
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
    ap.add_argument("--repeat", type=int, default=3, help="host/containers pairs (default 3)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat: must be at least 1")
    engine = Engine()
    pairs: list[tuple[float, float]] = []
    try:
        image = engine.image("runtime")
        with tempfile.TemporaryDirectory(prefix="dat-bench-containers-") as d:
            tmp = Path(d)
            print(f"paper example, {args.steps} lockstep steps, slowest agent's step rate:")
            for k in range(args.repeat):
                host = host_rate(args.steps, args.seed, tmp)
                cont = container_rate(engine, image, args.steps, args.seed, tmp)
                pairs.append((host, cont))
                print(f"  {k + 1}/{args.repeat}: host {host:6.0f} steps/s, containers {cont:6.0f} "
                      f"steps/s (each process in its own container, via the router), ratio "
                      f"{cont / host:.2f}", flush=True)  # fmt: skip
            size = engine.size_mb(image)
            pull = pull_mb(engine, image, tmp)
    finally:
        engine.close()
    ratios = [c / h for h, c in pairs]
    print(f"  ratio containers / host: median {statistics.median(ratios):.2f} "
          f"(from {min(ratios):.2f} to {max(ratios):.2f})")  # fmt: skip
    print(f"runtime image: {size:.0f} MB, pull size (layers gzip-compressed) {pull:.0f} MB")


if __name__ == "__main__":
    main()
