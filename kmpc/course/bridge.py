"""The namespace the checks read: a student's variables and functions as plain data.

:class:`KernelNamespace` asks a running kernel (the grader's way: the checks, their references and
the points stay in the grader's process); :class:`LocalNamespace` reads a notebook's own
``globals()`` through the same codec (a student's local check), so both see the same values.
"""
from __future__ import annotations

import contextlib
import json
import pathlib
import signal
import threading
import time

from . import remote

MISSING = object()


class GradingTimeout(Exception):
    pass


class KernelStopped(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds):
    """Raise :class:`GradingTimeout` in the main thread after ``seconds`` (no limit elsewhere)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGALRM"):
        yield
        return

    def handler(signum, frame):
        raise GradingTimeout(f"the test took longer than {seconds} s")
    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


class RemoteError(Exception):
    """The student's code raised: its type name, message and ``(function, line)`` where it did."""

    def __init__(self, type_name, message, where):
        super().__init__(message)
        self.type_name, self.where = type_name, where


class RemoteFunction:
    """A student's function (or one it returned): calling it sends the arguments as plain data."""

    def __init__(self, namespace, handle):
        self.namespace, self.handle = namespace, handle

    def __call__(self, *args):
        return self.namespace.call(self.handle, args)


class _Namespace:
    def get(self, name, default=None):
        value = self._value(self._exchange({"op": "get", "name": name}))
        return default if value is MISSING else value

    def __contains__(self, name):
        return self.get(name, MISSING) is not MISSING

    seed = 0              # of the grader's hidden inputs (a fresh one per grading run)

    def call(self, handle, args):
        return self._value(self._exchange({"op": "call", "handle": handle, "args": remote.encode(list(args))}))

    def _value(self, reply):
        if reply.get("missing"):
            return MISSING
        if "error" in reply:
            e = reply["error"]
            where = e.get("where")
            raise RemoteError(str(e.get("type", "Error")), str(e.get("message", "")),
                              tuple(where) if isinstance(where, list) and len(where) == 2 else None)
        return remote.decode(reply.get("value"), handle=lambda i: RemoteFunction(self, i))


class LocalNamespace(_Namespace):
    """A notebook's ``globals()`` in this process, read through the codec (values become plain data)."""

    def __init__(self, namespace):
        self.namespace = namespace

    def _exchange(self, req):
        reply = remote.answer(json.loads(json.dumps(req)), self.namespace)
        return json.loads(json.dumps(reply))

    def limit(self, seconds):
        return time_limit(seconds)


REPLY_MIME = "application/x-kmpc-reply"  # how the kernel hands its answer back: an output of this type

# the kernel side of a request: answered by kmpc.course.remote in its own namespace, handed back as an output
_PUBLISH = f"""
def publish(request, namespace):
    import json
    from IPython.display import publish_display_data
    text = json.dumps(answer(json.loads(request), namespace))
    publish_display_data({{{REPLY_MIME!r}: text}})
"""


class KernelNamespace(_Namespace):
    """The namespace of the notebook that ran in ``kernel`` (a :class:`kmpc.course.kernel.Kernel`);
    each request is code the kernel runs, its reply an output of type :data:`REPLY_MIME` (no file is
    shared); no call runs past ``deadline`` (epoch seconds). ``seed`` draws the grader's hidden inputs."""

    def __init__(self, kernel, deadline, seed=0):
        self.kernel, self.deadline, self.test_deadline = kernel, deadline, deadline
        self.seed = seed
        source = pathlib.Path(remote.__file__).read_text(encoding="utf-8")
        r = kernel.execute(f"__kmpc_remote__ = {{'__name__': 'kmpc_remote'}}\n"
                           f"exec(compile({source!r}, {remote.REMOTE_FILE!r}, 'exec'), __kmpc_remote__)\n"
                           f"exec({_PUBLISH!r}, __kmpc_remote__)",
                           max(1.0, deadline - time.time()))
        if r["status"] != "ok":
            raise KernelStopped(f"the grader could not reach the kernel ({r['ename']}: {r['evalue'][:200]})")

    @contextlib.contextmanager
    def limit(self, seconds):
        self.test_deadline = min(self.deadline, time.time() + seconds)
        try:
            yield
        finally:
            self.test_deadline = self.deadline

    def _exchange(self, req):
        left = self.test_deadline - time.time()
        if left <= 0:
            raise GradingTimeout("the time for this test ran out")
        code = f"__kmpc_remote__['publish']({json.dumps(req)!r}, globals())"
        r = self.kernel.execute(code, left, capture=REPLY_MIME)
        if r["status"] in ("interrupted", "killed"):
            raise GradingTimeout(f"your code took longer than the {left:.0f} s left for this test")
        if r["status"] == "died":
            raise KernelStopped("the kernel stopped while the grader called your code")
        if r["status"] == "error":
            raise RemoteError(r["ename"], r["evalue"], None)
        text = r.get("captured")
        if not isinstance(text, str):
            raise KernelStopped("the kernel gave no answer to the grader's request")
        if len(text) > remote.MAX_REPLY_BYTES:
            raise KernelStopped("the kernel's answer is too large")
        try:
            reply = json.loads(text)
        except ValueError as err:
            raise KernelStopped(f"the kernel gave no readable answer ({type(err).__name__})") from err
        if not isinstance(reply, dict):
            raise KernelStopped("the kernel gave no readable answer")
        return reply
