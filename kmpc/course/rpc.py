"""The grader <-> kernel protocol: the checks read a student's variables and call its functions as plain data.

The grader never holds a student's object: it asks the kernel for a variable or calls one of its
functions, and receives plain data (numbers, strings, arrays, lists, dicts; functions as handles to
call again). This module is both ends of that exchange:

* the codec (:func:`encode`, :func:`decode`), both sides'; decoding never runs code (arrays are
  ``.npy`` bytes read with ``allow_pickle=False``);
* the kernel side (:func:`answer`, :func:`publish`, :data:`FACTORIES`): the grader sends this file's
  text to the kernel and runs it there in a fresh namespace (so nothing the notebook patched
  beforehand is in it; the grader side is defined there too, and never used);
* the grader side, the namespace the checks read: :class:`KernelNamespace` asks a running kernel
  (the grader's way: the checks, their references and the points stay in the grader's process);
  :class:`LocalNamespace` reads a notebook's own ``globals()`` through the same codec (a student's
  local check), so both see the same values.

Inputs that are objects (the pendulum, a torch tensor, a random generator, a model's step
function, ...) are sent as :func:`make` requests and built in the kernel by :data:`FACTORIES`.
A factory runs on the kernel's copy of the package, in which what the exercise teaches is withheld
(:mod:`kmpc.course.withhold`), so it calls none of that: only the system, the prediction model's own
step functions (:class:`kmpc.nmpc.PredictionModel`), the MPC config and the training code's
``make_ensemble``.
"""
import base64
import contextlib
import io
import json
import pathlib
import signal
import threading
import time
import traceback
import types

import numpy as np

MAX_DEPTH = 12
MAX_REPLY_BYTES = 64 * 2 ** 20   # a reply larger than this is refused (no answer here is that big)
REPLY_MIME = "application/x-kmpc-reply"  # how the kernel hands its answer back: an output of this type
REMOTE_FILE = "<kmpc-remote>"    # this module's file name when it runs in a kernel


class make:
    """A request to build object ``kind`` (a key of :data:`FACTORIES`) in the kernel from ``kw``."""

    def __init__(self, kind, **kw):
        self.kind, self.kw = kind, kw


class Opaque:
    """An object that has no plain form (only its type is sent)."""

    def __init__(self, type_name):
        self.type_name = type_name

    def __repr__(self):
        return f"<{self.type_name}>"


class ModuleData:
    """A torch module as data: its type name, ``widths`` (if it has them) and named parameters."""

    def __init__(self, type_name, widths, params):
        self.type_name, self.widths, self.params = type_name, widths, params


# ----- the codec -----

def _array_to_plain(a, is_torch=False):
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return {"__array__": base64.b64encode(buf.getvalue()).decode("ascii"), "torch": is_torch}


def encode(v, handles=None, depth=0):
    """``v`` as JSON-able plain data; a callable becomes a handle registered in ``handles`` (or opaque)."""
    if depth > MAX_DEPTH:
        return {"__object__": "too deeply nested"}
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, make):
        return {"__make__": v.kind, "kw": {k: encode(x, None, depth + 1) for k, x in v.kw.items()}}
    if isinstance(v, np.generic):
        return v.item() if not isinstance(v, np.void) else {"__object__": "numpy record"}
    if isinstance(v, np.ndarray):
        return _array_to_plain(v) if v.dtype != object else {"__object__": "object array"}
    torch = _torch()
    if torch is not None and isinstance(v, torch.Tensor):
        return _array_to_plain(v.detach().cpu().numpy(), True)
    if torch is not None and isinstance(v, torch.nn.Module):
        params = {n: q.detach().cpu().numpy() for n, q in v.named_parameters()}
        widths = getattr(v, "widths", None)
        return {"__module__": type(v).__name__, "params": encode(params, None, depth + 1),
                "widths": encode(list(widths) if widths is not None else None, None, depth + 1)}
    if isinstance(v, dict):
        return {"__dict__": [[encode(k, None, depth + 1), encode(x, handles, depth + 1)] for k, x in v.items()]}
    if isinstance(v, (list, tuple)):
        return {"__list__": [encode(x, handles, depth + 1) for x in v], "tuple": isinstance(v, tuple)}
    if type(v).__name__ == "DM":  # a CasADi matrix
        return _array_to_plain(np.array(v.full()))
    if callable(v):
        if handles is None:
            return {"__object__": "function"}
        handles.append(v)
        return {"__handle__": len(handles) - 1}
    return {"__object__": type(v).__name__}


def decode(v, handle=None, factories=None, depth=0):
    """The value of plain data ``v``; ``handle(i)`` builds what a function handle becomes, ``factories``
    builds :func:`make` requests (the kernel side only)."""
    if depth > MAX_DEPTH:
        raise ValueError("too deeply nested")
    if not isinstance(v, (dict, list)):
        return v
    if isinstance(v, list):
        return [decode(x, handle, factories, depth + 1) for x in v]
    rec = lambda x: decode(x, handle, factories, depth + 1)
    if "__array__" in v:
        a = np.load(io.BytesIO(base64.b64decode(v["__array__"])), allow_pickle=False)
        torch = _torch() if v.get("torch") else None
        return torch.as_tensor(a) if torch is not None else a
    if "__dict__" in v:
        return {_key(rec(k)): rec(x) for k, x in v["__dict__"]}
    if "__list__" in v:
        items = [rec(x) for x in v["__list__"]]
        return tuple(items) if v.get("tuple") else items
    if "__module__" in v:
        return ModuleData(str(v["__module__"]), rec(v["widths"]), rec(v["params"]))
    if "__handle__" in v:
        return handle(int(v["__handle__"])) if handle is not None else Opaque("function")
    if "__make__" in v:
        if factories is None or v["__make__"] not in factories:
            raise ValueError(f"cannot build {v['__make__']!r} here")
        return factories[v["__make__"]](**{k: rec(x) for k, x in v["kw"].items()})
    if "__object__" in v:
        return Opaque(str(v["__object__"]))
    raise ValueError("not plain data")


def _key(k):
    return tuple(k) if isinstance(k, list) else k


def _torch():
    import sys
    return sys.modules.get("torch")


# ----- the kernel side -----

COURSE_CASE = "pendulum"  # the case study the exercises are set on (notebooks 01-04); a check builds it by this name


def _course_system():
    from kmpc.systems import make_system
    return make_system(COURSE_CASE)


def _nominal(method):
    from kmpc.nmpc import PredictionModel
    p = _course_system()
    return getattr(PredictionModel("nominal", "nominal"), method)(p, p.mpc_dt)


def _model_discrete(weights):
    """The numpy one-step map of the course case's nominal model plus the residual MLP ``weights``
    ``(W1, b1, W2, b2)`` (a learned model's :attr:`kmpc.nmpc.PredictionModel.weights`)."""
    from kmpc.nmpc import PredictionModel
    p = _course_system()
    W = tuple(np.asarray(w, float) for w in weights)
    return PredictionModel("learned", "nominal", W).discrete_numpy(p, p.mpc_dt)


def _knode_ensemble(widths, seed, x, u):
    from kmpc.knode import make_ensemble
    return make_ensemble(_course_system(), tuple(widths), seed, x, u)


def _mpc_config(**changes):
    from dataclasses import replace
    return replace(_course_system().config.mpc, **changes)


def _tensor(value):
    import torch
    return torch.as_tensor(np.asarray(value))


FACTORIES = {
    COURSE_CASE: _course_system,
    "tensor": _tensor,
    "rng": lambda seed: np.random.default_rng(seed),
    "namespace": lambda **fields: types.SimpleNamespace(**fields),
    "knode_ensemble": _knode_ensemble,
    "nominal_discrete": lambda: _nominal("discrete_numpy"),
    "nominal_step_function": lambda: _nominal("step_function"),
    "model_discrete": _model_discrete,
    "mpc_config": _mpc_config,
    "at_most": lambda threshold: (lambda g: g <= threshold),
    "constant": lambda value: (lambda g: value),
}

_HANDLES = []


def _where(tb):
    """The function and line of the last frame of the student's code in traceback ``tb`` (the package's
    own frames, a withheld function's among them, and this module's left out)."""
    import os
    import sys
    kmpc = sys.modules.get("kmpc")
    package = os.path.dirname(os.path.abspath(kmpc.__file__)) + os.sep if getattr(kmpc, "__file__", None) else None
    frames = [f for f in traceback.extract_tb(tb) if f.filename != REMOTE_FILE
              and not (package and os.path.abspath(f.filename).startswith(package))]
    return [frames[-1].name, frames[-1].lineno] if frames else None


def answer(req, namespace):
    """The reply to ``req``: ``get`` a variable of ``namespace``, ``call`` a handle or send its ``source``."""
    try:
        if req["op"] == "source":  # a function's own text, to see what it calls
            import inspect
            try:
                return {"value": inspect.getsource(_HANDLES[req["handle"]])}
            except (OSError, TypeError):
                return {"value": None}
        if req["op"] == "get":
            name = req["name"]
            reply = {"value": encode(namespace[name], _HANDLES)} if name in namespace else {"missing": True}
        else:
            f = _HANDLES[req["handle"]]
            args = decode(req["args"], factories=FACTORIES)
            reply = {"value": encode(f(*args), _HANDLES)}
    except Exception as err:
        reply = {"error": {"type": type(err).__name__, "message": str(err)[:300], "where": _where(err.__traceback__)}}
    return reply


def publish(request, namespace):
    """Answer ``request`` (JSON text) on ``namespace`` and hand the reply back as an output of type
    :data:`REPLY_MIME` (no file is shared): what the grader's :class:`KernelNamespace` calls in the kernel."""
    import json
    from IPython.display import publish_display_data
    text = json.dumps(answer(json.loads(request), namespace))
    publish_display_data({REPLY_MIME: text})


# ----- the grader side -----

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
        return self._value(self._exchange({"op": "call", "handle": handle, "args": encode(list(args))}))

    def _value(self, reply):
        if reply.get("missing"):
            return MISSING
        if "error" in reply:
            e = reply["error"]
            where = e.get("where")
            raise RemoteError(str(e.get("type", "Error")), str(e.get("message", "")),
                              tuple(where) if isinstance(where, list) and len(where) == 2 else None)
        return decode(reply.get("value"), handle=lambda i: RemoteFunction(self, i))


class LocalNamespace(_Namespace):
    """A notebook's ``globals()`` in this process, read through the codec (values become plain data)."""

    def __init__(self, namespace):
        self.namespace = namespace

    def _exchange(self, req):
        reply = answer(json.loads(json.dumps(req)), self.namespace)
        return json.loads(json.dumps(reply))

    def limit(self, seconds):
        return time_limit(seconds)


class KernelNamespace(_Namespace):
    """The namespace of the notebook that ran in ``kernel`` (a :class:`kmpc.course.kernel.Kernel`);
    each request is code the kernel runs, its reply an output of type :data:`REPLY_MIME` (no file is
    shared); no call runs past ``deadline`` (epoch seconds). ``seed`` draws the grader's hidden inputs."""

    def __init__(self, kernel, deadline, seed=0):
        self.kernel, self.deadline, self.test_deadline = kernel, deadline, deadline
        self.seed = seed
        source = pathlib.Path(__file__).read_text(encoding="utf-8")
        r = kernel.execute(f"__kmpc_remote__ = {{'__name__': 'kmpc_remote'}}\n"
                           f"exec(compile({source!r}, {REMOTE_FILE!r}, 'exec'), __kmpc_remote__)",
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
        if len(text) > MAX_REPLY_BYTES:
            raise KernelStopped("the kernel's answer is too large")
        try:
            reply = json.loads(text)
        except ValueError as err:
            raise KernelStopped(f"the kernel gave no readable answer ({type(err).__name__})") from err
        if not isinstance(reply, dict):
            raise KernelStopped("the kernel gave no readable answer")
        return reply
