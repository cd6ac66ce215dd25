"""The rings' worker processes: ``locate_frame``'s ``ring_executor`` for the daemon and the benches.

The per-ring work is many small numpy calls that hold the GIL, so threads barely overlap it;
processes do. Each ring is sent only what it reads (locate._RoiTask), and the poses are the same
bits as inline. This module only starts and looks after the processes; the daemon decides how
many (``[pipeline] processes``) and what to do when one dies (service/daemon.py, ``_RingPool``).
"""

from __future__ import annotations

import faulthandler
import multiprocessing
import multiprocessing.process
import os
import signal
import threading
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from ringlocd.pipeline import edges
from ringlocd.pipeline.register import ring_template
from ringlocd.pipeline.uncertainty import r95

_START_BLOCKED = {signal.SIGINT, signal.SIGTERM}  # held off a starting worker (ring_processes)


def ring_processes(processes: int) -> ProcessPoolExecutor:
    """A pool of ``processes`` worker processes for the rings (``locate_frame``'s
    ``ring_executor``), started before it is returned. Use it in a ``with`` block, or shut it
    down.

    They are spawned, not forked: a fork copies a process's threads' locks (Zenoh's, ONNX
    Runtime's) in whatever state they were, and a spawned worker imports only the pipeline. As
    with any spawned pool, the caller's main module is imported again in each worker, so a
    script must keep its work under ``if __name__ == "__main__":``, and the ``clock`` given to
    ``locate_frame`` must be picklable (``time.perf_counter`` is).
    """
    pool = ProcessPoolExecutor(
        processes, mp_context=multiprocessing.get_context("spawn"), initializer=_worker_start
    )
    try:
        # Every submission with no idle worker starts one, which imports the pipeline and fills
        # its caches (_worker_start) before it takes a task. The workers are started with
        # SIGINT and SIGTERM blocked, as a child inherits its parent's mask: a Ctrl-C (sent to
        # the terminal's whole process group) or systemd's stop (sent to every process) during
        # their second of imports would otherwise kill them with a traceback each, and break
        # the pool before it was handed out. _worker_start then decides what each signal does.
        # All of them are spawned here, within the mask, as no worker is idle before its
        # second of imports is over (the pool's own thread, started here too, keeps the mask).
        starting = None
        try:
            starting = signal.pthread_sigmask(signal.SIG_BLOCK, _START_BLOCKED)
            futures = [pool.submit(os.getpid) for _ in range(processes)]
        finally:
            if starting is not None:
                signal.pthread_sigmask(signal.SIG_SETMASK, starting)
        for f in futures:
            f.result()
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    return pool


def _worker_start() -> None:
    """A ring worker's set-up: signals, a watch on its parent, crash stacks, warm caches.

    Ctrl-C (SIGINT, sent to a terminal's whole process group) is left to the parent, which ends
    the pool when it stops. SIGTERM ends the worker whatever its parent's disposition was: the
    pool sends it to the survivors when one worker dies, and systemd's stop to every process. A
    worker holds both ends of the pool's pipes, so it would not notice a parent that died
    outright (SIGKILL, the OOM killer); a thread waits on the parent's sentinel and exits then.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C pending since the start is dropped
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # A SIGTERM that came during the start ends the worker here, as it would have then.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    faulthandler.enable()  # a native crash leaves its stack on stderr (the journal)
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with, args=(parent,), daemon=True).start()
    # The first ring of each worker would otherwise fill these caches (about 150 ms).
    edges.unblur_radii((20.0, 8.0), 1.0)
    ring_template()
    r95(np.eye(3))


def _exit_with(parent: multiprocessing.process.BaseProcess) -> None:
    parent.join()
    os._exit(1)
