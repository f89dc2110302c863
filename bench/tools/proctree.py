"""Process trees from /proc, for the benches that measure a run and every process it started."""
from __future__ import annotations

import os
import subprocess
import threading
import time


def descendants(root: int) -> list[int]:
    """Every live process below ``root`` (children, their children, ...)."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as fh:
                ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue  # exited while we looked
        children.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def tree_memory_mib(root: int) -> dict[str, float]:
    """Resident (RSS) and proportional (PSS: shared pages split between the processes sharing them)
    memory of ``root`` and all its descendants, in MiB; PSS does not count shared memory twice."""
    rss = pss = 0
    for pid in [root, *descendants(root)]:
        try:
            with open(f"/proc/{pid}/smaps_rollup") as fh:
                for line in fh:
                    if line.startswith("Rss:"):
                        rss += int(line.split()[1])
                    elif line.startswith("Pss:"):
                        pss += int(line.split()[1])
        except (OSError, ValueError, IndexError):
            continue  # exited while we looked
    return {"rss": rss / 1024, "pss": pss / 1024}


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds process ``pid`` has used so far (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            fields = fh.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    except (OSError, ValueError, IndexError):
        return 0.0


CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def wait_sampling_memory(proc: subprocess.Popen, interval_s: float = 0.5) -> tuple[str | None, dict[str, float]]:
    """Wait for ``proc`` (``proc.communicate()``: its captured stderr, if piped) while sampling
    :func:`tree_memory_mib` of its process tree every ``interval_s``; (stderr, peak RSS and PSS in MiB, and
    ``cpu_s``: the CPU seconds of every process of the tree, as last sampled, so a process's last interval may
    be missing: a measure of the work done that depends little on how loaded the machine is)."""
    peak = {"rss": 0.0, "pss": 0.0}
    cpu: dict[int, float] = {}

    def sample() -> None:
        while proc.poll() is None:
            m = tree_memory_mib(proc.pid)
            peak.update({k: max(peak[k], m[k]) for k in peak})
            for pid in [proc.pid, *descendants(proc.pid)]:
                cpu[pid] = max(cpu.get(pid, 0.0), cpu_seconds(pid))
            time.sleep(interval_s)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    _, err = proc.communicate()
    sampler.join()
    return err, {**peak, "cpu_s": sum(cpu.values())}
