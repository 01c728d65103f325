"""One Jupyter kernel that runs a submission's code under a deadline that always holds.

:class:`Kernel` executes code and waits for the reply within a time limit; past it, the kernel is
interrupted, and if it does not answer within :data:`INTERRUPT_GRACE` seconds (a loop that ignores
SIGINT, a blocking C call), its whole process group is killed.
"""
from __future__ import annotations

import os
import queue
import shutil
import tempfile
import time

INTERRUPT_GRACE = 5.0   # seconds a kernel gets to answer an interrupt before it is killed
START_TIMEOUT = 60.0    # seconds a kernel gets to start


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

    def kill(self):
        """Kill the kernel's process group at once."""
        self.alive = False
        try:
            self.km.kill_kernel()
        except Exception:  # already gone
            pass

    def close(self):
        self.alive = False
        try:
            self.kc.stop_channels()
        except Exception:
            pass
        try:
            self.km.shutdown_kernel(now=True)
        except Exception:  # already gone
            pass
        shutil.rmtree(self._sockets, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
