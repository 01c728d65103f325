"""One Jupyter kernel that runs a submission's code under a deadline that always holds.

:class:`Kernel` executes code and waits for the reply within a time limit; past it, the kernel is
interrupted, and if it does not answer within :data:`INTERRUPT_GRACE` seconds (a loop that ignores
SIGINT, a blocking C call), its whole process group is killed.
"""
from __future__ import annotations

import functools
import os
import pathlib
import queue
import shutil
import signal
import tempfile
import time

INTERRUPT_GRACE = 5.0   # seconds a kernel gets to answer an interrupt before it is killed
START_TIMEOUT = 60.0    # seconds a kernel gets to start
REAP_TIMEOUT = 10.0     # seconds the processes of a killed kernel get to be gone


def _descendants(pid):
    """The process ids below ``pid`` (Linux ``/proc``; empty elsewhere or once it is gone)."""
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        for children in pathlib.Path(f"/proc/{p}/task").glob("*/children"):
            try:
                kids = [int(c) for c in children.read_text().split()]
            except (OSError, ValueError):
                continue
            found += kids
            todo += kids
    return found


def _running(pid):
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        stat = pathlib.Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


def _kill(pids):
    """SIGKILL ``pids`` (at once after they were listed, so that no id can have been reused)."""
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:  # gone already
            pass


def _wait_gone(pids, timeout=REAP_TIMEOUT):
    """Wait, at most ``timeout`` seconds, until none of ``pids`` runs. The kill of a sandbox's PID
    namespace is asynchronous: its processes are still there for a moment after the kernel's command ended."""
    deadline = time.monotonic() + timeout
    while any(_running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.02)


class KernelDied(RuntimeError):
    pass


def _manager(wrap):
    """A KernelManager class whose kernel command is passed through ``wrap`` (e.g. into a sandbox)."""
    from jupyter_client import KernelManager

    if wrap is None:
        return KernelManager

    class Wrapped(KernelManager):
        def format_kernel_cmd(self, extra_arguments=None):
            return wrap(super().format_kernel_cmd(extra_arguments))
    return Wrapped


class Kernel:
    """A fresh ``python3`` kernel in folder ``cwd`` with environment ``env``; ``wrap(cmd)`` is the
    command that starts it (default: ``cmd`` itself); its sockets go in a new folder in ``sockets_dir``."""

    def __init__(self, cwd, env, wrap=None, sockets_dir=None):
        # local sockets: no TCP port, works without a network
        self._sockets = tempfile.mkdtemp(prefix="kmpc-sock-", dir=sockets_dir)
        self.km = _manager(wrap)(kernel_name="python3", transport="ipc", ip=os.path.join(self._sockets, "k"))
        self.km.connection_file = os.path.join(self._sockets, "kernel.json")
        self.km.start_kernel(cwd=str(cwd), env=env)
        self.kc = self.km.client()
        self.kc.start_channels()
        try:
            self.kc.wait_for_ready(timeout=START_TIMEOUT)
        except RuntimeError as err:
            self.close()
            raise KernelDied(f"the kernel did not start: {err}") from err
        self.alive = True

    def execute(self, code, timeout):
        """Run ``code`` within ``timeout`` seconds. Returns ``dict(status, ename, evalue)`` with status
        ``'ok'``, ``'error'``, ``'interrupted'`` (stopped at the time-out, the kernel still usable),
        ``'killed'`` (stopped at the time-out by killing the kernel) or ``'died'``."""
        if not self.alive:
            return dict(status="died", ename="KernelDied", evalue="the kernel is not running")
        msg_id = self.kc.execute(code, store_history=False, allow_stdin=False, stop_on_error=False)
        reply = self._reply(msg_id, time.time() + max(0.1, timeout))
        if reply is None:
            self.km.interrupt_kernel()
            reply = self._reply(msg_id, time.time() + INTERRUPT_GRACE)
            if reply is None:
                self.kill()
                return dict(status="killed", ename="TimeoutError", evalue="killed at the time-out")
            return dict(status="interrupted", ename="TimeoutError", evalue="interrupted at the time-out")
        if reply == "died":
            self.alive = False
            return dict(status="died", ename="KernelDied", evalue="the kernel stopped")
        content = reply["content"]
        if content.get("status") == "ok":
            return dict(status="ok", ename="", evalue="")
        return dict(status="error", ename=content.get("ename", "Error"), evalue=str(content.get("evalue", "")))

    def _reply(self, msg_id, deadline):
        """The execute reply of ``msg_id`` before ``deadline``, ``None`` past it, ``'died'`` if the kernel stopped."""
        while True:
            self._drain_iopub()
            left = deadline - time.time()
            if left <= 0:
                return None
            try:
                msg = self.kc.get_shell_msg(timeout=min(left, 1.0))
            except queue.Empty:
                if not self.km.is_alive():
                    return "died"
                continue
            if msg.get("parent_header", {}).get("msg_id") == msg_id:
                return msg

    def _drain_iopub(self):
        """Discard the kernel's published output (its outputs are not graded; only replies are read)."""
        try:
            while True:
                self.kc.get_iopub_msg(timeout=0)
        except queue.Empty:
            pass

    def _processes(self):
        """The kernel's command and every process below it."""
        pid = getattr(self.km.provisioner, "pid", None) if self.km.provisioner else None
        return [pid, *_descendants(pid)] if pid else []

    def _end(self, *stops):
        """Kill every process the kernel started (one in a session of its own included), call ``stops`` (each
        may find its part gone already; they are bound methods, so a wrong name fails here and is not taken
        for "already gone"), and return once none of the kernel's processes runs."""
        self.alive = False
        pids = self._processes()
        _kill(pids[1:])
        for stop in stops:
            try:
                stop()
            except Exception:  # already gone
                pass
        _wait_gone(pids)

    def kill(self):
        """Kill the kernel's process group at once, and every process it started."""
        self._end(functools.partial(self.km.shutdown_kernel, now=True))

    def close(self):
        """Stop the kernel and every process it started, and return once none of them runs."""
        self._end(self.kc.stop_channels, functools.partial(self.km.shutdown_kernel, now=True))
        shutil.rmtree(self._sockets, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
