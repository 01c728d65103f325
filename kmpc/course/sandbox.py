"""The sandbox a submission's kernel runs in: bubblewrap (``bwrap``), built from an allowlist.

The kernel sees only what it needs, each mounted where it asks: the system's programs and libraries
and the interpreter with its packages, read-only; the package (the copy with the exercise's steps
withheld, :mod:`kmpc.course.withhold`) and the grader's data file, read-only; its own home with its
work folder, its jupyter sockets and its compiled-model cache, writable; an empty ``/tmp`` and
``/dev/shm`` of bounded size. No repository, no ``.git``, no other submission, no home of the
grader. It has no network (a namespace with only a down loopback), its own PID, IPC and UTS
namespaces (it sees no other process, and every process it starts ends with it: bwrap's
``--die-with-parent``), no capabilities, and limits on its memory (address space per process, and
all its processes and in-memory folders together in a cgroup where the grader may make one), its
processes and the size of a file it writes (``prlimit``).

Run by root (CI, a grading server), bwrap sets the mounts up and the kernel then runs under a user id
of its own (:func:`uid_for`, one per submission graded at once, so that one kernel's processes do not
count against another's limit), with no capability and ``no_new_privs``: it can neither undo the
sandbox's mounts nor write a file that is not its own. Run by another user, bwrap makes an
unprivileged user namespace (``--unshare-user``, the kernel is uid 65534 in it, nested user
namespaces disabled) with every capability dropped. :func:`problem` says why the sandbox cannot run
on this machine, and ``grade`` then refuses untrusted work (``--trusted`` grades without it).
"""
from __future__ import annotations

import contextlib
import functools
import os
import pathlib
import shutil
import subprocess
import sys
import time

KERNEL_HOME = "/home/student"        # the kernel's HOME; its work folder is KERNEL_HOME/work
PACKAGE_MOUNT = "/opt/kmpc"          # the package copy (PYTHONPATH)
DATA_MOUNT = "/opt/kmpc-data"        # the grader's data for the exercises (plain arrays)
FIRST_UID = 420000                   # kernels' user ids when the grader runs as root: FIRST_UID + slot

MEMORY_BYTES = 6 * 2 ** 30           # address space per process (torch and CasADi with an exercise's work fit)
KERNEL_MEMORY_BYTES = 4 * 2 ** 30    # memory of all a kernel's processes and its in-memory folders (a cgroup)
MAX_PROCESSES = 256                  # processes and threads of one kernel's user id
MAX_FILE_BYTES = 256 * 2 ** 20       # the largest file a kernel may write
TMP_BYTES = 512 * 2 ** 20            # its /tmp, /dev/shm and compiled-model cache, each (in memory)
HOME_BYTES = 512 * 2 ** 20           # its home and work folder (in memory)

# the host's files a kernel may read besides the interpreter (dynamic loader, locale, time zone)
ETC = ("ld.so.cache", "ld.so.conf", "ld.so.conf.d", "localtime", "alternatives", "nsswitch.conf")
SYSTEM = ("/usr", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32")


def as_root():
    return hasattr(os, "geteuid") and os.geteuid() == 0


def uid_for(slot):
    """The user id of the kernel graded in ``slot`` (root only; an id no account uses)."""
    return FIRST_UID + int(slot)


@functools.lru_cache(maxsize=None)
def problem():
    """Why the sandbox cannot run here (``None`` if it can): no bwrap, or bwrap cannot make its namespaces."""
    if sys.platform != "linux":
        return f"the sandbox needs Linux (this is {sys.platform})"
    if shutil.which("bwrap") is None:
        return "bubblewrap is not installed (Debian: apt-get install bubblewrap)"
    if as_root() and shutil.which("setpriv") is None:
        return "setpriv (util-linux) is missing: as root the kernel is started under a user id of its own with it"
    probe = Sandbox(sockets=None, package=None, data=None, uid=uid_for(0))
    try:
        res = subprocess.run(probe.command(["/bin/true"]), capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as err:
        return f"bwrap did not run: {err}"
    if res.returncode != 0:
        return f"bwrap cannot make its namespaces here: {res.stderr.strip()[-300:]}"
    return None


def available():
    """Whether a kernel can be sandboxed on this machine (see :func:`problem` for why not)."""
    return problem() is None


def memory_cgroup(name, limit):
    """A new memory cgroup ``name`` below this process's own, holding at most ``limit`` bytes (cgroup v2,
    else v1's memory controller), or ``None`` where none can be made here (no cgroup file system, or not
    writable: a container that forbids it). Its processes are killed by the kernel's OOM killer past it."""
    try:
        lines = pathlib.Path("/proc/self/cgroup").read_text().splitlines()
    except OSError:
        return None
    places = []
    for line in lines:
        _, controllers, path = line.split(":", 2)
        if controllers == "" and "memory" in _read("/sys/fs/cgroup/cgroup.controllers"):
            places.append(("/sys/fs/cgroup" + path, "memory.max", ("memory.swap.max", "0")))
        elif "memory" in controllers.split(","):
            places.append(("/sys/fs/cgroup/memory" + path, "memory.limit_in_bytes", None))
    for base, limit_file, extra in places:
        folder = os.path.join(base, name)
        try:
            os.mkdir(folder)
        except OSError:
            continue
        try:
            with open(os.path.join(folder, limit_file), "w") as fh:
                fh.write(str(int(limit)))
            if extra is not None and os.path.exists(os.path.join(folder, extra[0])):
                with open(os.path.join(folder, extra[0]), "w") as fh:
                    fh.write(extra[1])
            return folder
        except OSError:
            with contextlib.suppress(OSError):
                os.rmdir(folder)
    return None


def _read(path):
    try:
        return pathlib.Path(path).read_text()
    except OSError:
        return ""


def interpreter_folders():
    """The interpreter's installation folders (a virtual environment and its base), resolved."""
    out = []
    for p in (sys.prefix, sys.base_prefix, os.path.dirname(os.path.realpath(sys.executable))):
        p = pathlib.Path(p).resolve()
        if p.name == "bin":
            p = p.parent
        if p not in out and not any(p.is_relative_to(o) for o in out):
            out = [o for o in out if not o.is_relative_to(p)] + [p]
    return sorted(out)


class Sandbox:
    """How to start a command in the sandbox.

    ``sockets``: a folder of the grader's for the kernel's jupyter sockets and connection file (the one
    folder the kernel shares with the grader, at the same path; as root a small file system of its own,
    see :meth:`prepare`); ``package``: a folder holding ``kmpc/``, read-only at :data:`PACKAGE_MOUNT`;
    ``data``: read-only at :data:`DATA_MOUNT`; ``notebook``: the submission, read-only in the kernel's
    work folder; ``compiled``: compiled models (``.so``) the kernel may load, read-only in its own
    compiled-model cache; ``uid``: its user id when the grader runs as root. The kernel's home, its work
    folder and that cache live in memory, in file systems of bounded size that end with it, so
    nothing it writes reaches the disk or the grader. Arguments given as ``None`` are left out."""

    def __init__(self, sockets, package, data, uid, notebook=None, compiled=()):
        self.sockets, self.package, self.data, self.notebook = sockets, package, data, notebook
        self.compiled, self.uid, self.mounted, self.cgroup = tuple(compiled), int(uid), False, None

    @property
    def as_root_uid(self):
        """The kernel's user id where the grader runs as root (it then owns the kernel's files), else ``None``."""
        return self.uid if as_root() else None

    def prepare(self):
        """Make the sockets' folder the kernel's: as root, a file system of 4 MB of its own (so that files
        the kernel writes there reach no disk) owned by the kernel's user id; and, where this process may
        make one, a memory cgroup of :data:`KERNEL_MEMORY_BYTES` for all the kernel's processes."""
        if not as_root() or self.sockets is None:
            return
        self.cgroup = memory_cgroup(f"kmpc-kernel-{self.uid}-{os.getpid()}", KERNEL_MEMORY_BYTES)
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size=4m,nr_inodes=256,mode=0700,uid={self.uid},"
                              f"gid={self.uid}", "kmpc-sockets", str(self.sockets)], capture_output=True, text=True)
        self.mounted = res.returncode == 0
        if not self.mounted:  # a container that forbids mounts: a plain folder of the kernel's
            os.chown(self.sockets, self.uid, self.uid)

    def release(self):
        """Undo :meth:`prepare` (after the kernel has ended)."""
        if self.mounted:
            subprocess.run(["umount", "-l", str(self.sockets)], capture_output=True)
            self.mounted = False
        if self.cgroup is not None:
            for _ in range(50):  # its last processes may take a moment to leave
                try:
                    os.rmdir(self.cgroup)
                    break
                except FileNotFoundError:
                    break
                except OSError:
                    time.sleep(0.1)
            self.cgroup = None

    def _mounts(self):
        # first the fresh file systems, so that a folder of the grader's under /tmp is mounted over them
        args = ["--proc", "/proc", "--dev", "/dev"]
        for d, size in (("/tmp", TMP_BYTES), ("/dev/shm", TMP_BYTES)):
            args += ["--perms", "1777", "--size", str(size), "--tmpfs", d]
        made = {"/tmp", "/dev", "/dev/shm", "/proc"}

        def parents(dest):  # bwrap makes missing parents 0700: make them readable first
            for p in reversed(pathlib.PurePosixPath(dest).parents):
                if str(p) != "/" and str(p) not in made:
                    made.add(str(p))
                    args.extend(["--perms", "0755", "--dir", str(p)])

        for d in SYSTEM:
            if os.path.islink(d):
                args.extend(["--symlink", os.readlink(d), d])
            elif os.path.isdir(d):
                args.extend(["--ro-bind", d, d])
        for name in ETC:
            if os.path.exists(f"/etc/{name}"):
                parents(f"/etc/{name}")
                args.extend(["--ro-bind", f"/etc/{name}", f"/etc/{name}"])
        for d in interpreter_folders():
            if not any(d.is_relative_to(s) for s in SYSTEM if os.path.isdir(s) and not os.path.islink(s)):
                parents(d)
                args.extend(["--ro-bind", str(d), str(d)])
        parents(KERNEL_HOME)
        args += ["--perms", "1777", "--size", str(HOME_BYTES), "--tmpfs", KERNEL_HOME,
                 "--perms", "1777", "--dir", f"{KERNEL_HOME}/work"]
        if self.notebook is not None:
            args += ["--ro-bind", str(self.notebook), f"{KERNEL_HOME}/work/{pathlib.Path(self.notebook).name}"]
        if self.package is not None:
            parents(PACKAGE_MOUNT)
            cache = f"{PACKAGE_MOUNT}/build/casadi"
            args += ["--ro-bind", str(self.package), PACKAGE_MOUNT,
                     "--perms", "1777", "--size", str(TMP_BYTES), "--tmpfs", f"{PACKAGE_MOUNT}/build",
                     "--perms", "1777", "--dir", cache]
            for lib in self.compiled:
                args += ["--ro-bind", str(lib), f"{cache}/{pathlib.Path(lib).name}"]
        if self.data is not None:
            parents(DATA_MOUNT)
            args.extend(["--ro-bind", str(self.data), DATA_MOUNT])
        if self.sockets is not None:
            parents(self.sockets)
            args.extend(["--bind", str(self.sockets), str(self.sockets)])
        return args

    def command(self, cmd):
        """``cmd`` (a list) as it starts in the sandbox."""
        limits = ["prlimit", f"--as={MEMORY_BYTES}", f"--fsize={MAX_FILE_BYTES}", "--core=0"]
        if self.cgroup is not None:  # the command joins the kernel's cgroup first, and everything it starts with it
            limits = ["sh", "-c", 'echo $$ > "$0" && exec "$@"', os.path.join(self.cgroup, "cgroup.procs"), *limits]
        if as_root():
            limits.append(f"--nproc={MAX_PROCESSES}")
        bwrap = ["bwrap", "--unshare-pid", "--unshare-net", "--unshare-ipc", "--unshare-uts", "--unshare-cgroup-try",
                 "--die-with-parent", "--hostname", "sandbox", *self._mounts(),
                 # ipykernel would take the PID namespace's init for a dead parent; bwrap ends it with the grader
                 "--unsetenv", "JPY_PARENT_PID", "--chdir", f"{KERNEL_HOME}/work"]
        if as_root():  # bwrap sets up as root; the kernel runs under its own id, with no capability left
            bwrap += ["--cap-drop", "ALL", "--cap-add", "CAP_SETUID", "--cap-add", "CAP_SETGID", "--",
                      "setpriv", f"--reuid={self.uid}", f"--regid={self.uid}", "--clear-groups",
                      "--inh-caps=-all", "--bounding-set=-all", "--no-new-privs"]
        else:
            bwrap += ["--unshare-user", "--uid", "65534", "--gid", "65534", "--disable-userns",
                      "--cap-drop", "ALL", "--"]
        return [*limits, *bwrap, *cmd]
