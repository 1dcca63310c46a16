"""Run a Python control loop the way a real-time loop should run: ``nmpcgen.realtime()``.

    with nmpcgen.realtime(cpu=1, priority=10) as rt:   # rt says what was applied
        while flying:
            solver.set_reference(yref); solver.prepare(); u = solver.feedback(x); ...

Inside the block the process is pinned to one CPU (``os.sched_setaffinity``), runs under the
``SCHED_FIFO`` real-time policy at ``priority`` where the system permits it (Linux: root or
``CAP_SYS_NICE``, or an ``rtprio`` limit; refused silently otherwise and reported in the result), uses
one torch thread, and Python's garbage collector is frozen and off (the runtime creates no reference
cycles per step, so nothing piles up).  Everything is restored on leaving the block.

On a loaded machine the scheduler, not the solver, makes the tail: the soak benchmark
(``python -m nmpcgen.soak --latency``) shows the step time's p99 against its median with and without
this.  A ``SCHED_FIFO`` loop that never sleeps holds its CPU (Linux leaves others 5 % by default,
``/proc/sys/kernel/sched_rt_runtime_us``): a real loop sleeps until its next period.
"""

from __future__ import annotations

import contextlib
import gc
import os


@contextlib.contextmanager
def realtime(cpu: int | None = None, priority: int | None = 10, threads: int | None = 1, gc_off: bool = True):
    """Pin, prioritise and quiet the calling process for the block; yields a dict of what was applied
    (``cpu``, ``policy``: "fifo" or "unchanged" and why, ``threads``, ``gc``).

    ``cpu``: the CPU to run on (default: the highest-numbered one the process may use; None-like
    values keep the affinity when pinning is not supported).  ``priority``: SCHED_FIFO priority
    (1-99), None to leave the policy alone.  ``threads``: torch intra-op threads (None: unchanged).
    ``gc_off``: ``gc.freeze()`` then ``gc.disable()``."""
    applied: dict = {}
    old_aff = old_policy = old_threads = None
    was_gc = gc.isenabled()
    try:
        if hasattr(os, "sched_setaffinity"):
            old_aff = os.sched_getaffinity(0)
            target = max(old_aff) if cpu is None else int(cpu)
            if target not in old_aff:
                raise ValueError(f"cpu {target}: not among the CPUs this process may use ({sorted(old_aff)})")
            os.sched_setaffinity(0, {target})
            applied["cpu"] = target
        if priority is not None and hasattr(os, "sched_setscheduler"):
            if not 1 <= int(priority) <= 99:
                raise ValueError(f"priority {priority}: expected 1 to 99")
            old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
                applied["policy"] = f"fifo {int(priority)}"
            except PermissionError:
                old_policy = None
                applied["policy"] = "unchanged (SCHED_FIFO not permitted: needs CAP_SYS_NICE or an rtprio limit)"
        if threads is not None:
            import torch

            old_threads = torch.get_num_threads()
            torch.set_num_threads(int(threads))
            applied["threads"] = int(threads)
        if gc_off:
            gc.collect()
            gc.freeze()
            gc.disable()
            applied["gc"] = "frozen, off"
        yield applied
    finally:
        if gc_off:
            gc.unfreeze()
            if was_gc:
                gc.enable()
        if old_threads is not None:
            import torch

            torch.set_num_threads(old_threads)
        if old_policy is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, old_policy[0], old_policy[1])
        if old_aff is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, old_aff)
