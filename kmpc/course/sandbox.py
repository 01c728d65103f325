"""The OS sandbox a submission's kernel runs in, where the machine has one.

With unprivileged user namespaces (``unshare -r -m -n``, util-linux) the kernel gets no network
(a namespace with only a down loopback), a PID namespace of its own (it sees no other process, and every
process it starts ends with the kernel), the repository read-only, empty temporary folders but for
its own, and the folders listed to hide
(the exercises' sources and checks, the submissions, the stage cache) replaced by empty ones; the
compiled-model cache (``build/casadi``) is a private copy-on-write layer, so a kernel can compile into
it without changing the real one. Without them the
kernel runs as the grader's user, with the grader's view of the file system; see exercises/README.md.
"""
from __future__ import annotations

import functools
import pathlib
import shlex
import shutil
import subprocess

UNSHARE = ("unshare", "-r", "-m", "-n", "-p", "-f", "--kill-child", "--mount-proc")  # -p: every process of the submission ends with its kernel


@functools.lru_cache(maxsize=None)
def available():
    """Whether this machine lets an unprivileged process make the namespaces the sandbox needs."""
    if shutil.which("unshare") is None or shutil.which("mount") is None:
        return False
    probe = "mount -t tmpfs none /mnt 2>/dev/null || mount -t tmpfs none /tmp"
    try:
        return subprocess.run([*UNSHARE, "sh", "-c", probe], capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False


SHARED_TMP = ("/tmp", "/var/tmp", "/dev/shm")  # replaced by empty ones: other submissions' folders live there


def wrapper(read_only=(), hide=(), caches=(), scratch=None, keep=()):
    """A function ``cmd -> cmd`` that starts ``cmd`` in the sandbox, or ``None`` where there is none:
    the folders ``read_only`` mounted read-only; ``/tmp``, ``/var/tmp`` and ``/dev/shm`` emptied but
    for the folders ``keep`` (the submission's own, at their paths; read-only if in ``read_only``);
    the folders ``hide`` covered by empty ones; each folder of ``caches`` (inside a hidden one) a
    private copy-on-write layer over its real contents, its writes kept in ``scratch``."""
    if not available():
        return None
    q = lambda d: shlex.quote(str(d))
    steps = ["set -e"]
    for d in read_only:
        steps += [f"mount --bind {q(d)} {q(d)}", f"mount -o remount,bind,ro {q(d)} {q(d)}"]
    steps += _keep_only(keep, read_only)
    layers = []
    for i, c in enumerate(caches):  # the real cache bound read-only before its parent is hidden
        low, up, work = (pathlib.Path(scratch) / f"cache{i}-{k}" for k in ("lower", "upper", "work"))
        for d in (low, up, work):
            d.mkdir(parents=True, exist_ok=True)
        steps += [f"mount --bind {q(c)} {q(low)}", f"mount -o remount,bind,ro {q(low)} {q(low)}"]
        layers.append(f"mkdir -p {q(c)}; mount -t overlay overlay -o lowerdir={q(low)},upperdir={q(up)},"
                      f"workdir={q(work)} {q(c)} || cp -a {q(low)}/. {q(c)}/")
    for d in hide:  # a hidden folder under /tmp is gone already
        holds_cache = any(pathlib.Path(c).is_relative_to(d) for c in caches)
        opts = "size=256m" if holds_cache else "ro,size=4k"
        steps.append(f"if [ -d {q(d)} ]; then mount -t tmpfs -o {opts} none {q(d)}; fi")
    script = "; ".join(steps + layers) + '; exec "$@"'
    return lambda cmd: [*UNSHARE, "sh", "-c", script, "sandbox", *cmd]


def _keep_only(keep, read_only):
    """Shell steps that empty the shared temporary folders but for the folders ``keep``."""
    steps = ["mount -t tmpfs -o size=1m none /mnt"]  # a holding place while /tmp is replaced
    for i, d in enumerate(keep):
        steps += [f"mkdir /mnt/k{i}", f"mount --rbind {shlex.quote(str(d))} /mnt/k{i}"]
    steps += [f"if [ -d {t} ]; then mount -t tmpfs -o size=512m,mode=1777 none {t}; fi" for t in SHARED_TMP]
    for i, d in enumerate(keep):
        q = shlex.quote(str(d))
        steps += [f"mkdir -p {q}", f"mount --rbind /mnt/k{i} {q}"]
        if d in read_only:
            steps.append(f"mount -o remount,bind,ro {q} {q}")
    return steps + ["umount -l /mnt"]
