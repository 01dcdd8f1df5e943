"""Real Ray clusters on this machine for tests: `ray start` on 127.0.0.1, torn down by pid.

On Linux Ray replaces `--node-ip-address=127.0.0.1` with the machine's address and its servers
listen on every interface. `local_only=True` makes a single-node cluster listen on 127.0.0.1
alone (Ray's single-machine mode, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0); a driver then needs the
same setting to find the node (`driver_env`), and no second node can join.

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


LOCAL_ONLY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
HIDE = 'mount -t tmpfs s2-hidden "$0" && exec "$@"'  # sh -c HIDE FOLDER COMMAND...


def can_hide() -> bool:
    """Whether this process may give a command a mount namespace (root, or CAP_SYS_ADMIN)."""
    probe = tempfile.mkdtemp(prefix="s2hide")
    try:
        res = subprocess.run(
            ["unshare", "--mount", "--propagation", "private", "sh", "-c", HIDE, probe, "true"],
            capture_output=True,
            timeout=30,
        )
        return res.returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False
    finally:
        shutil.rmtree(probe, ignore_errors=True)


class RayCluster:
    """A head node (and optionally more nodes) on 127.0.0.1; `address` for RAY_ADDRESS."""

    def __init__(
        self,
        head_cpus: int = 2,
        head_gpus: float | None = None,
        memory: int | None = None,
        local_only: bool = False,
    ) -> None:
        """`head_gpus` None: as Ray detects them; `memory` (bytes) None: as Ray detects it."""
        self.local_only = local_only
        # Short: Ray's unix sockets live under it and socket paths are limited to 107 bytes.
        self.temp = Path(tempfile.mkdtemp(prefix="s2ray", dir="/tmp"))
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self._start(
            "--head",
            f"--port={self.port}",
            "--node-ip-address=127.0.0.1",
            f"--num-cpus={head_cpus}",
            *([f"--num-gpus={head_gpus:g}"] if head_gpus is not None else []),
            *([f"--memory={memory}"] if memory is not None else []),
            "--include-dashboard=false",
            "--disable-usage-stats",
            f"--temp-dir={self.temp}",
        )

    def driver_env(self) -> dict[str, str]:
        """What a driver (an `s2` command, a stage) needs in its environment to use this cluster."""
        return {"RAY_ADDRESS": self.address, **(LOCAL_ONLY if self.local_only else {})}

    def _start(self, *args: str, hide: Path | None = None) -> None:
        ray = Path(sys.executable).parent / "ray"
        env = dict(
            os.environ, RAY_USAGE_STATS_ENABLED="0", **(LOCAL_ONLY if self.local_only else {})
        )
        env.pop("RAY_ADDRESS", None)
        # The node's daemons (and so its workers) in a mount namespace of their own, an empty
        # tmpfs over `hide`: a node that does not have the driver's disk there.
        wrap = (
            ["unshare", "--mount", "--propagation", "private", "sh", "-c", HIDE, str(hide)]
            if hide is not None
            else []
        )
        res = subprocess.run(
            [*wrap, str(ray), "start", *args], capture_output=True, text=True, env=env, timeout=120
        )
        if res.returncode != 0:
            self.stop()
            raise RuntimeError(f"ray start {' '.join(args)} failed:\n{res.stdout}\n{res.stderr}")

    def add_node(self, cpus: int = 1, gpus: float | None = None, hide: Path | None = None) -> None:
        """One more raylet joining the head: a cluster of several nodes on one machine. `gpus`
        are logical (Ray schedules on the number given; no device needs to be there). `hide`:
        a folder this node and its workers see empty (`can_hide`), as a node without the
        driver's disk would."""
        if self.local_only:
            raise ValueError("a local_only cluster is a single node (Ray refuses a second one)")
        before = self.nodes()
        self._start(
            f"--address={self.address}",
            "--node-ip-address=127.0.0.1",
            f"--num-cpus={cpus}",
            *([f"--num-gpus={gpus:g}"] if gpus is not None else []),
            "--disable-usage-stats",
            hide=hide,
        )
        deadline = time.time() + 60
        while time.time() < deadline and self.nodes() <= before:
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
