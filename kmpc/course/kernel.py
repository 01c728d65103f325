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
IDLE_WAIT = 5.0         # seconds the published outputs of a finished execution get to arrive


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


def _tail(log, n=400):
    """The last ``n`` characters of the file ``log`` (empty if there is none)."""
    try:
        with open(log, "rb") as fh:
            fh.seek(max(0, os.fstat(fh.fileno()).st_size - n))
            return " ".join(fh.read().decode("utf-8", "replace").split())
    except (OSError, TypeError):
        return ""


def _kernel_processes(pid):
    """The processes below ``pid`` that run the IPython kernel itself (not a sandbox's own helpers)."""
    out = []
    for p in _descendants(pid):
        try:
            argv = pathlib.Path(f"/proc/{p}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if any(a.endswith(b"ipykernel_launcher") or a == b"ipykernel" for a in argv):
            out.append(p)
    return out


def _manager(sandbox):
    """A KernelManager class whose kernel starts in ``sandbox`` (a :class:`kmpc.course.sandbox.Sandbox`)."""
    from jupyter_client import KernelManager

    if sandbox is None:
        return KernelManager

    class Sandboxed(KernelManager):
        def format_kernel_cmd(self, extra_arguments=None):
            return sandbox.command(super().format_kernel_cmd(extra_arguments))

        def write_connection_file(self, **kwargs):
            super().write_connection_file(**kwargs)
            if sandbox.as_root_uid is not None:  # the kernel, under its own user id, reads it
                os.chown(self.connection_file, sandbox.as_root_uid, sandbox.as_root_uid)

        def interrupt_kernel(self):
            """SIGINT to the kernel itself: the sandbox's own processes (bwrap, its init) are left alone."""
            pid = getattr(self.provisioner, "pid", None) if self.provisioner else None
            for p in _kernel_processes(pid) if pid else []:
                try:
                    os.kill(p, signal.SIGINT)
                except OSError:
                    pass
    return Sandboxed


class Kernel:
    """A fresh ``python3`` kernel in folder ``cwd`` with environment ``env``, in ``sandbox`` (a
    :class:`kmpc.course.sandbox.Sandbox`, its sockets in the sandbox's folder for them) or, without one,
    as this process's user with its sockets in a new folder in ``sockets_dir``."""

    def __init__(self, cwd, env, sockets_dir=None, sandbox=None, start_timeout=START_TIMEOUT, log=None):
        # local sockets: no TCP port, works without a network; in a sandbox, in the folder it may write
        self._own_sockets = sandbox is None
        self._sockets = tempfile.mkdtemp(prefix="kmpc-sock-", dir=sockets_dir) if sandbox is None else str(sandbox.sockets)
        self.km = _manager(sandbox)(kernel_name="python3", transport="ipc", ip=os.path.join(self._sockets, "k"))
        self.km.connection_file = os.path.join(self._sockets, "kernel.json")
        self.alive = False
        try:
            if log is not None:  # the kernel's own stdout and stderr (start-up errors among them)
                with open(log, "ab") as fh:
                    self.km.start_kernel(cwd=str(cwd), env=env, stdout=fh, stderr=fh)
            else:
                self.km.start_kernel(cwd=str(cwd), env=env)
            self.kc = self.km.client()
            self.kc.start_channels()
            self.kc.wait_for_ready(timeout=max(1.0, start_timeout))
        except Exception as err:
            self.close()
            said = _tail(log)
            raise KernelDied(f"the kernel did not start: {type(err).__name__}: {str(err)[:300]}"
                             + (f" (it said: {said})" if said else "")) from err
        self.alive = True

    def execute(self, code, timeout, capture=None):
        """Run ``code`` within ``timeout`` seconds. Returns ``dict(status, ename, evalue)`` with status
        ``'ok'``, ``'error'``, ``'interrupted'`` (stopped at the time-out, the kernel still usable),
        ``'killed'`` (stopped at the time-out by killing the kernel) or ``'died'``; with ``capture`` (a
        MIME type), also ``captured``: the last output of that type the code displayed (or None)."""
        if not self.alive:
            return dict(status="died", ename="KernelDied", evalue="the kernel is not running", captured=None)
        msg_id = self.kc.execute(code, store_history=False, allow_stdin=False, stop_on_error=False)
        self._want, self._got, self._idle = (msg_id, capture), None, False
        reply = self._reply(msg_id, time.time() + max(0.1, timeout))
        if capture is not None and isinstance(reply, dict):  # outputs come on another socket: wait for idle
            deadline = time.time() + IDLE_WAIT
            while not self._idle and time.time() < deadline:
                self._drain_iopub(wait=0.05)
        out = self._result(reply, msg_id)
        out["captured"] = self._got
        return out

    def _result(self, reply, msg_id):
        """The outcome of the execution ``msg_id`` from its ``reply`` (None past the time limit: interrupt, then kill)."""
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

    def _drain_iopub(self, wait=0.0):
        """Read the kernel's published output: kept only where :meth:`execute` asked to capture it (the
        notebook's own outputs are not graded)."""
        want_id, mime = getattr(self, "_want", (None, None))
        try:
            while True:
                msg = self.kc.get_iopub_msg(timeout=wait)
                wait = 0.0
                if msg.get("parent_header", {}).get("msg_id") != want_id:
                    continue
                kind, content = msg.get("msg_type"), msg.get("content", {})
                if kind == "status" and content.get("execution_state") == "idle":
                    self._idle = True
                elif mime is not None and kind == "display_data" and mime in content.get("data", {}):
                    self._got = content["data"][mime]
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
        kc = getattr(self, "kc", None)
        self._end(*([kc.stop_channels] if kc is not None else []), functools.partial(self.km.shutdown_kernel, now=True))
        if self._own_sockets:
            shutil.rmtree(self._sockets, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
