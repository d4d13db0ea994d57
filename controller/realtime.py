"""Ask the OS for what helps a 1 kHz Python loop, and report what was granted.

CPU affinity (the loop's own core), a real-time FIFO priority, locked memory (no page faults
in the loop), a wake-up latency of 0 on the loop's CPU (PM QoS: idle, it polls instead of
halting, so the loop resumes from its sleep with warm caches and no wake-up exit; cyclictest
asks the same of every CPU),
and the garbage collector kept out of the loop (frozen and disabled; the loop allocates almost
nothing and frees by reference counting). Each request may be refused (not root, no
CAP_SYS_NICE, containers); the loop runs correctly either way.
"""

from __future__ import annotations

import ctypes
import gc
import os
import struct
import sys
from typing import Any

MCL_CURRENT, MCL_FUTURE = 1, 2
CPU_LATENCY_QOS = "/dev/cpu_dma_latency"


def request_realtime(
    cpu: int | None = None, priority: int = 40, poll_idle: bool = True
) -> dict[str, Any]:
    """Apply what can be applied; {"feature": granted-or-reason} for the status block.

    poll_idle: keep the loop's CPU out of deep idle states (PM QoS, see _hold_cpu_latency)."""
    granted: dict[str, Any] = {}
    try:
        cpus = sorted(os.sched_getaffinity(0))
        target = cpu if cpu is not None else cpus[-1]
        os.sched_setaffinity(0, {target})
        granted["cpu_affinity"] = target
        _LOOP_CPU[0] = target
    except (OSError, AttributeError, IndexError) as exc:
        granted["cpu_affinity"] = f"refused: {exc}"
    try:
        # RESET_ON_FORK: nothing the controller starts (threads, processes) inherits FIFO.
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
        granted["realtime_priority"] = f"SCHED_FIFO {priority}"
    except (OSError, AttributeError) as exc:
        granted["realtime_priority"] = f"refused: {exc}"
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            granted["locked_memory"] = True
        else:
            granted["locked_memory"] = f"refused: {os.strerror(ctypes.get_errno())}"
    except OSError as exc:
        granted["locked_memory"] = f"refused: {exc}"
    if poll_idle:
        granted["cpu_latency_qos"] = _hold_cpu_latency(0, cpu=_LOOP_CPU[0])
    gc.collect()
    gc.freeze()
    gc.disable()
    granted["gc"] = "frozen and disabled in the loop"
    # Other threads (command channel, trial log) must hand the interpreter back quickly.
    sys.setswitchinterval(0.0002)
    granted["switch_interval_s"] = sys.getswitchinterval()
    return granted


def demote_current_thread() -> None:
    """Helper threads of the loop's process (command channel, trial log, status): normal
    priority, any CPU but the loop's. They inherit the loop's FIFO priority and CPU when
    started after `request_realtime`; left there they would compete with it for its core."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        cpus = set(range(os.cpu_count() or 1))
        loop_cpu = _LOOP_CPU[0]
        others = cpus - {loop_cpu} if loop_cpu is not None and len(cpus) > 1 else cpus
        os.sched_setaffinity(0, others)
    except (OSError, AttributeError):
        pass


_LOOP_CPU: list[int | None] = [None]
_QOS_FD: list[int] = []  # the PM QoS request lasts while this descriptor is open
_QOS_CPU: list[tuple[str, str]] = []  # (sysfs file, value to restore)
CPU_RESUME_LATENCY = "/sys/devices/system/cpu/cpu{}/power/pm_qos_resume_latency_us"


def _hold_cpu_latency(us: int, path: str = CPU_LATENCY_QOS, cpu: int | None = None) -> str:
    """Ask the kernel for at most `us` microseconds of CPU wake-up latency, held until
    `release_realtime` (or the process ends). With 0 the idle CPU stays in cpuidle's polling
    state, so a loop that sleeps most of its period does not pay the deepest idle state's exit
    at every wake-up (figures: docs/benchmarks.md).

    With `cpu`, only that CPU's resume latency is set (sysfs, "n/a" = poll, restored on
    release): the other CPUs keep halting when idle (on a VM, a polling vCPU is a busy one
    to the host, which then takes it away more often). Else, or if that is refused, the
    machine-wide request (/dev/cpu_dma_latency)."""
    if _QOS_FD or _QOS_CPU:
        return f"{us} us" + (f" on cpu {cpu}" if _QOS_CPU else "")
    if cpu is not None and us == 0 and path == CPU_LATENCY_QOS:
        sysfs = CPU_RESUME_LATENCY.format(cpu)
        try:
            with open(sysfs) as f:
                old = f.read().strip()
            if old == "n/a":  # left by a controller that was killed: restore to no limit
                old = "0"
            with open(sysfs, "w") as f:
                f.write("n/a")
            _QOS_CPU.append((sysfs, old))
            return f"{us} us on cpu {cpu}"
        except OSError:
            pass  # the machine-wide request below
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        return f"refused: {exc.strerror or exc}"
    try:
        os.write(fd, struct.pack("i", us))
    except OSError as exc:
        os.close(fd)
        return f"refused: {exc.strerror or exc}"
    _QOS_FD.append(fd)
    return f"{us} us"


def release_realtime() -> None:
    """Back to normal scheduling (before blocking shutdown work)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    while _QOS_FD:
        os.close(_QOS_FD.pop())
    while _QOS_CPU:
        sysfs, old = _QOS_CPU.pop()
        try:
            with open(sysfs, "w") as f:
                f.write(old)
        except OSError:
            pass
    gc.enable()
