"""Memory and CPU of a launched graph's processes (``bidex bench graph``): RSS of every node
process group sampled in a thread, and the CPU seconds each node spent over the requests."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of one process."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _group_usage(pgid: int) -> tuple[int, float]:
    """(RSS [kB], CPU [s]) of every process in process group ``pgid`` (a node and whatever
    it started)."""
    rss, cpu = 0, 0.0
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if os.getpgid(int(d.name)) == pgid:
                rss += _rss_kb(int(d.name))
                cpu += _cpu_s(int(d.name))
        except (ProcessLookupError, PermissionError):
            continue
    return rss, cpu


class RssSampler:
    """Samples the graph's RSS (all node process groups) every ``period`` seconds, and the CPU
    seconds each node spent between :meth:`mark` and :meth:`stop`."""

    def __init__(self, graph, period: float = 0.5) -> None:
        self.graph, self.period = graph, period
        self.peak_total_mb = 0.0
        self.peak_mb: dict[str, float] = {}
        self.cpu_s: dict[str, float] = {}
        self._cpu0: dict[str, float] | None = None
        self._marked = 0.0
        self._result: dict | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            total = 0.0
            for name, pid in self.graph.pids().items():
                kb, cpu = _group_usage(pid) if pid else (0, 0.0)
                self.peak_mb[name] = max(self.peak_mb.get(name, 0.0), kb / 1024)
                self.cpu_s[name] = cpu
                total += kb / 1024
            self.peak_total_mb = max(self.peak_total_mb, total)

    def idle_share(self, seconds: float) -> dict[str, float]:
        """The share of one core each node uses over ``seconds`` with nothing requested: what
        an idle graph takes from the cores a request will need."""
        cpu0 = {n: _group_usage(p)[1] if p else 0.0 for n, p in self.graph.pids().items()}
        t0 = time.monotonic()
        time.sleep(seconds)
        cpu1 = {n: _group_usage(p)[1] if p else 0.0 for n, p in self.graph.pids().items()}
        wall = time.monotonic() - t0
        return {n: round((cpu1[n] - cpu0.get(n, 0.0)) / wall, 3) for n in cpu1}

    def mark(self) -> None:
        """Start of the measured request: CPU seconds count from here."""
        self._cpu0 = {n: _group_usage(p)[1] if p else 0.0 for n, p in self.graph.pids().items()}
        self._marked = time.monotonic()

    def stop(self) -> dict:
        if self._result is not None:
            return self._result
        self._stop.set()
        self._thread.join(timeout=5.0)
        out = {"peak_total_mb": round(self.peak_total_mb, 1),
               "peak_per_node_mb": {k: round(v, 1) for k, v in self.peak_mb.items()}}
        if self._cpu0 is not None:
            now = {n: _group_usage(p)[1] if p else 0.0 for n, p in self.graph.pids().items()}
            out["request_cpu_s"] = {n: round(now[n] - self._cpu0.get(n, 0.0), 1) for n in now}
            out["request_wall_s"] = round(time.monotonic() - self._marked, 1)
        self._result = out
        return out
