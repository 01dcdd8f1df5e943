"""Real Ray clusters on this machine for tests: `ray start` on 127.0.0.1, torn down by pid.

`ray stop` would stop every Ray on the machine (a teammate's too), so a cluster here is
stopped by terminating exactly the processes it started: those whose command line names its
private temporary folder, which every Ray daemon of a node carries.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class RayCluster:
    """A head node (and optionally more nodes) on 127.0.0.1; `address` for RAY_ADDRESS."""

    def __init__(self, head_cpus: int = 2) -> None:
        # Short: Ray's unix sockets live under it and socket paths are limited to 107 bytes.
        self.temp = Path(tempfile.mkdtemp(prefix="s2ray", dir="/tmp"))
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self._start(
            "--head",
            f"--port={self.port}",
            "--node-ip-address=127.0.0.1",
            f"--num-cpus={head_cpus}",
            "--include-dashboard=false",
            "--disable-usage-stats",
            f"--temp-dir={self.temp}",
        )

    def _start(self, *args: str) -> None:
        ray = Path(sys.executable).parent / "ray"
        env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
        env.pop("RAY_ADDRESS", None)
        res = subprocess.run(
            [str(ray), "start", *args], capture_output=True, text=True, env=env, timeout=120
        )
        if res.returncode != 0:
            self.stop()
            raise RuntimeError(f"ray start {' '.join(args)} failed:\n{res.stdout}\n{res.stderr}")

    def add_node(self, cpus: int = 1) -> None:
        """A second raylet joining the head: a two-node cluster on one machine."""
        self._start(
            f"--address={self.address}",
            "--node-ip-address=127.0.0.1",
            f"--num-cpus={cpus}",
            "--disable-usage-stats",
        )
        deadline = time.time() + 60
        while time.time() < deadline and self.nodes() < 2:
            time.sleep(0.5)

    def nodes(self) -> int:
        """Raylets running for this cluster (each names the head's port or our temp dir)."""
        return sum(1 for p in self._procs() if "raylet" in p.name())

    def _procs(self) -> list[psutil.Process]:
        mine = []
        marks = (str(self.temp), f"--gcs-address={self.address}", f"--gcs_address={self.address}")
        for p in psutil.process_iter(["cmdline"]):
            try:
                cmd = " ".join(p.info["cmdline"] or [])
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            if any(m in cmd for m in marks) and p.pid != os.getpid():
                mine.append(p)
        return mine

    def stop(self) -> None:
        """Terminate the cluster's daemons and their children: the dashboard and runtime-env
        agents rename themselves (`ray::DashboardAgent`) and carry no mark of their own."""
        family = {p.pid: p for p in self._procs()}
        for p in list(family.values()):
            with contextlib.suppress(psutil.NoSuchProcess):
                family.update((c.pid, c) for c in p.children(recursive=True))
        procs = list(family.values())
        for p in procs:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.terminate()
        _, alive = psutil.wait_procs(procs, timeout=10)
        for p in alive:
            with contextlib.suppress(psutil.NoSuchProcess):
                p.kill()
        shutil.rmtree(self.temp, ignore_errors=True)
