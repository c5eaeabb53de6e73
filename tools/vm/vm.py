#!/usr/bin/env python3
"""Run a command inside a QEMU micro-VM whose kernel has SocketCAN and a ``vcan0``.

Why: the host kernel of the development machine (and possibly of CI) has no CAN
(``AF_CAN`` fails, no ``vcan``), so the project's real SocketCAN path cannot run on
the host. This boots the distribution kernel (``linux-image-amd64``) under QEMU
and runs the command there, on the host's own file system.

How it works:

1. An initramfs is built once into a cache directory (``$DADHIL_VM_CACHE``,
   default ``/tmp/dadhil-vm-<uid>``), keyed by kernel version and this file's
   content: a static ``busybox`` with its applet links, the kernel modules for
   virtio-pci, 9p and overlayfs (with their ``modules.dep`` dependencies, in load
   order, decompressed if needed) and an ``/init`` script.
2. QEMU (``-accel tcg``: never KVM, it hangs on this machine; ``-cpu max``: the
   default qemu64 model lacks SSE4.2/AVX and numpy 2 dies with SIGILL on import;
   ``-nic none``; ``-m 1024 -smp 2``) boots ``/boot/vmlinuz-<version>`` with that
   initramfs and three 9p shares: the host's ``/`` read-only (``hostroot``), a
   fresh writable run directory on the host (``out``) and ``<cache>/guest-cache``
   (``cache``, writable: the guest's numba cache, which cannot share the host's
   because numba keys it by CPU model; saves about 10 s per run once filled).
3. ``/init`` loads the modules, mounts ``hostroot`` read-only under a tmpfs
   overlay (so the guest may write anywhere; its writes are lost at power-off),
   mounts ``out`` at ``/vmout`` and ``cache`` at ``/vmcache`` inside it and
   ``switch_root``s into it, running ``/vmout/stage2.sh`` (written by the host for
   this run).
4. ``stage2.sh`` mounts ``/proc``, ``/sys``, ``/dev`` (``/tmp`` stays the overlay's,
   so a checkout under the host's ``/tmp`` is visible) and
   ``/run``, loads ``vcan`` with the root's ``modprobe`` (the kernel version of the
   installed ``linux-image-amd64``, not the host's), brings ``vcan0`` up, changes to
   the caller's working directory and runs the command with the caller's ``PATH``,
   ``HOME`` and ``VIRTUAL_ENV`` plus ``VM_OUT=/vmout`` and
   ``NUMBA_CACHE_DIR=/vmcache/numba``; stdout, stderr and the exit
   code go to files in ``/vmout``, then it powers the VM off through sysrq.
5. The host prints the command's stdout and stderr and exits with its code.

Files the command writes under ``$VM_OUT`` are on the host in the run directory
(``--keep`` prints it and keeps it; ``run_in_vm(out_dir=...)`` chooses it).

Limits:

- TCG emulation: boot takes about 7-9 s, CPU-bound code runs about 20x slower
  than on the host (``import numpy`` 5.5 s, ``import numba`` 10 s); wall-clock
  timing inside the guest means little (use lockstep), and any wall-clock start
  timeout of the code under test may trip.
- The guest sees the host's root as it was (read-only, 9p; host files changing
  during the run may be seen or not). Nothing it writes outside ``/vmout``
  survives. No network (``-nic none``).
- Root on the host is assumed (QEMU's ``security_model=none`` writes the run
  directory's files as the QEMU process's user; the guest runs as root).
- Needs ``qemu-system-x86_64``, a ``/boot/vmlinuz-*`` with its
  ``/lib/modules/<version>`` (Debian: ``qemu-system-x86 linux-image-amd64``),
  ``busybox-static``; can-utils on the host are visible in the guest.
- The whole VM run has a timeout (``--timeout``, default 600 s); on timeout the
  VM is killed and the exit status is 124, and the error names the last step
  reached. The kernel console (its messages at ``loglevel=5``, then a
  ``vm-init:`` / ``vm-stage2:`` line per step of the init, and whatever the
  command writes to ``/dev/console``) is in ``console.log`` in the run directory;
  the host dates each step line as it appears (``VmResult.steps``, ``boot_s``).

Usage::

    tools/vm/run-in-vm.sh [--timeout S] [--keep] [--] CMD [ARG...]
    python3 tools/vm/vm.py ... (the same)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gzip
import hashlib
import lzma
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
QEMU = "qemu-system-x86_64"
BUSYBOX_CANDIDATES = ("/bin/busybox", "/usr/bin/busybox")
# Modules needed before the root can be mounted; their dependencies are added.
BOOT_MODULES = ("virtio_pci", "9pnet_virtio", "9p", "overlay")

INIT = r"""#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
echo "vm-init: started"
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
echo "vm-init: loading modules"
for m in $(cat /modules/order); do
    insmod /modules/$m || echo "vm-init: insmod $m failed"
done
echo "vm-init: mounting the host's root"
mkdir -p /lower /rw /newroot
i=0
until mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=262144 hostroot /lower; do
    i=$((i+1)); [ $i -ge 50 ] && { echo "vm-init: cannot mount hostroot"; poweroff -f; }
    sleep 0.1
done
mount -t tmpfs -o size=512m tmpfs /rw
mkdir -p /rw/upper /rw/work
mount -t overlay overlay -o lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work /newroot \
    || { echo "vm-init: overlay failed"; echo o > /proc/sysrq-trigger; }
echo "vm-init: mounting the run directory"
mkdir -p /newroot/vmout
mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 out /newroot/vmout \
    || { echo "vm-init: cannot mount out"; echo o > /proc/sysrq-trigger; }
mkdir -p /newroot/vmcache
mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 cache /newroot/vmcache \
    || echo "vm-init: cannot mount cache (going on without it)"
umount /proc /sys /dev 2>/dev/null
echo "vm-init: switch_root"
exec switch_root /newroot /bin/sh /vmout/stage2.sh
"""

STAGE2 = r"""#!/bin/sh
# Written by tools/vm/vm.py for one run; PID 1 of the guest after switch_root.
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
mkdir -p /dev/pts /dev/shm
mount -t devpts devpts /dev/pts
mount -t tmpfs tmpfs /dev/shm
# No tmpfs over /tmp: the overlay root is writable already, and a checkout (or the
# caller's working directory) may live under the host's /tmp.
mount -t tmpfs tmpfs /run
echo "vm-stage2: mounted /proc /sys /dev /run"
echo 1 > /proc/sys/kernel/sysrq
ip link set lo up
{
    modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0
} > /vmout/setup.log 2>&1 || echo "vm: vcan setup failed" >> /vmout/setup.log
echo "vm-stage2: vcan0 set up"
date +%s.%N > /vmout/t_start
export PATH=@PATH@ HOME=@HOME@ VM_OUT=/vmout LANG=C.UTF-8 TERM=dumb
# numba's cache is per CPU model: the host's does not fit the emulated CPU, so the
# guest keeps its own across runs (host: <cache dir>/guest-cache/numba).
if mountpoint -q /vmcache; then
    mkdir -p /vmcache/numba && export NUMBA_CACHE_DIR=/vmcache/numba
fi
@VENV@
echo "vm-stage2: command starts"
cd @CWD@ && sh /vmout/cmd.sh > /vmout/stdout 2> /vmout/stderr < /dev/null
echo $? > /vmout/rc.tmp
echo "vm-stage2: command done, exit $(cat /vmout/rc.tmp)"
date +%s.%N > /vmout/t_end
sync
mv /vmout/rc.tmp /vmout/rc
sync
echo o > /proc/sysrq-trigger
sleep 10
"""


class VmUnavailable(RuntimeError):
    """The host lacks what the VM needs (QEMU, a kernel, its modules, busybox)."""


@dataclasses.dataclass
class VmResult:
    returncode: int
    stdout: str
    stderr: str
    out_dir: Path
    wall_s: float  # QEMU start to exit, boot included
    cmd_s: float | None  # the command alone, guest clock
    timed_out: bool
    # (host seconds since QEMU started, console line) of the kernel's first line and
    # of each step of the init, stage 2 and the command (lines starting "vm-")
    steps: list[tuple[float, str]] = dataclasses.field(default_factory=list)

    @property
    def boot_s(self) -> float | None:
        """QEMU start to the command's start (kernel, init, mounts, vcan0)."""
        return next((t for t, line in self.steps if line == COMMAND_STARTS), None)

    def last_step(self) -> str:
        return last_step(self.steps)


def last_step(steps: list[tuple[float, str]]) -> str:
    """The step a run reached last, for an error message."""
    if not steps:
        return "no step reached (not even the kernel's first console line)"
    t, line = steps[-1]
    return f"last step {line!r} at {t:.1f} s"


COMMAND_STARTS = "vm-stage2: command starts"


class ConsoleWatch:
    """Follows the console log from a thread and dates each step line as it appears."""

    def __init__(self, path: Path, t0: float) -> None:
        self.path = path
        self.t0 = t0
        self.steps: list[tuple[float, str]] = []
        self._seen = 0
        self._kernel = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        try:
            with self.path.open("rb") as f:
                f.seek(self._seen)
                chunk = f.read()
        except OSError:
            return
        cut = chunk.rfind(b"\n") + 1
        self._seen += cut
        now = time.monotonic() - self.t0
        for raw in chunk[:cut].splitlines():
            line = raw.decode(errors="replace").strip()
            if not self._kernel and line:
                self._kernel = True
                self.steps.append((now, f"kernel: {line[:80]}"))
            if line.startswith("vm-"):
                self.steps.append((now, line))

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self._poll()

    def stop(self) -> list[tuple[float, str]]:
        self._stop.set()
        self._thread.join()
        self._poll()
        return self.steps


def find_kernel() -> tuple[Path, str]:
    """The newest /boot/vmlinuz-<v> that has /lib/modules/<v> with vcan."""
    found = []
    for image in Path("/boot").glob("vmlinuz-*"):
        version = image.name[len("vmlinuz-") :]
        moddir = Path("/lib/modules") / version
        if (moddir / "modules.dep").is_file() and os.access(image, os.R_OK):
            dep = (moddir / "modules.dep").read_text()
            if "/vcan.ko" in dep and "/9pnet_virtio.ko" in dep:
                found.append((image.stat().st_mtime, image, version))
    if not found:
        raise VmUnavailable(
            "no /boot/vmlinuz-* with /lib/modules/<version> carrying vcan and 9p "
            "(apt-get install linux-image-amd64)"
        )
    found.sort()
    _, image, version = found[-1]
    return image, version


def check_host() -> tuple[Path, str, str]:
    """(kernel image, version, busybox path), or VmUnavailable naming what is missing."""
    if shutil.which(QEMU) is None:
        raise VmUnavailable(f"{QEMU} not found (apt-get install qemu-system-x86)")
    busybox = next((b for b in BUSYBOX_CANDIDATES if os.access(b, os.X_OK)), None)
    if busybox is None:
        raise VmUnavailable("busybox not found (apt-get install busybox-static)")
    image, version = find_kernel()
    return image, version, busybox


def _module_order(version: str) -> list[str]:
    """Relative .ko paths for BOOT_MODULES and their dependencies, dependencies first."""
    moddir = Path("/lib/modules") / version
    deps: dict[str, list[str]] = {}
    by_name: dict[str, str] = {}
    for line in (moddir / "modules.dep").read_text().splitlines():
        path, _, rest = line.partition(":")
        deps[path] = rest.split()
        base = Path(path).name.split(".ko")[0]
        by_name[base.replace("-", "_")] = path
    builtin = (
        (moddir / "modules.builtin").read_text() if (moddir / "modules.builtin").exists() else ""
    )
    order: list[str] = []

    def visit(path: str) -> None:
        if path in order:
            return
        # modules.dep lists the deepest dependency last
        for d in reversed(deps.get(path, [])):
            visit(d)
        order.append(path)

    for name in BOOT_MODULES:
        path = by_name.get(name.replace("-", "_"))
        if path is None:
            if f"/{name}.ko" in builtin:
                continue
            raise VmUnavailable(f"kernel module {name} not found for {version}")
        visit(path)
    return order


def _read_module(path: Path) -> bytes:
    data = path.read_bytes()
    if path.name.endswith(".xz"):
        return lzma.decompress(data)
    if path.name.endswith(".zst"):
        out = subprocess.run(["zstd", "-dc", str(path)], check=True, capture_output=True)
        return out.stdout
    if path.name.endswith(".gz"):
        return gzip.decompress(data)
    return data


def cache_dir() -> Path:
    d = Path(os.environ.get("DADHIL_VM_CACHE") or f"/tmp/dadhil-vm-{os.getuid()}")
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    return d


def build_initramfs(version: str, busybox: str) -> Path:
    """The cached initramfs for this kernel version; built if missing."""
    key = hashlib.sha256((version + INIT + ",".join(BOOT_MODULES)).encode()).hexdigest()[:12]
    target = cache_dir() / f"initramfs-{version}-{key}.cpio.gz"
    if target.exists():
        return target
    moddir = Path("/lib/modules") / version
    with tempfile.TemporaryDirectory(dir=cache_dir()) as tmp:
        root = Path(tmp) / "root"
        for d in ("bin", "proc", "sys", "dev", "modules", "lower", "rw", "newroot"):
            (root / d).mkdir(parents=True)
        shutil.copy2(busybox, root / "bin/busybox")
        for applet in ("sh", "mount", "insmod", "switch_root", "mkdir", "cat", "sleep"):
            (root / "bin" / applet).symlink_to("busybox")
        names = []
        for rel in _module_order(version):
            name = Path(rel).name.split(".ko")[0] + ".ko"
            (root / "modules" / name).write_bytes(_read_module(moddir / rel))
            names.append(name)
        (root / "modules/order").write_text("\n".join(names) + "\n")
        init = root / "init"
        init.write_text(INIT)
        init.chmod(0o755)
        files = subprocess.run(
            ["find", ".", "-print0"], cwd=root, check=True, capture_output=True
        ).stdout
        cpio = subprocess.run(
            ["cpio", "--null", "-o", "-H", "newc", "--quiet"],
            cwd=root,
            input=files,
            check=True,
            capture_output=True,
        ).stdout
        partial = Path(tmp) / "initramfs.cpio.gz"
        partial.write_bytes(gzip.compress(cpio, compresslevel=6))
        os.replace(partial, target)
    return target


def _stage2(cwd: Path) -> str:
    venv = os.environ.get("VIRTUAL_ENV")
    return (
        STAGE2.replace(
            "@PATH@", shlex.quote(os.environ.get("PATH", "/usr/sbin:/usr/bin:/sbin:/bin"))
        )
        .replace("@HOME@", shlex.quote(os.environ.get("HOME", "/root")))
        .replace("@VENV@", f"export VIRTUAL_ENV={shlex.quote(venv)}" if venv else "")
        .replace("@CWD@", shlex.quote(str(cwd)))
    )


def run_in_vm(
    command: str | list[str],
    *,
    timeout: float = 600.0,
    out_dir: Path | None = None,
    cwd: Path | None = None,
) -> VmResult:
    """Boot the VM, run ``command`` (a shell string or an argv list) and collect it."""
    image, version, busybox = check_host()
    initramfs = build_initramfs(version, busybox)
    out = (
        Path(out_dir)
        if out_dir is not None
        else Path(tempfile.mkdtemp(dir=cache_dir(), prefix="run-"))
    )
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("rc", "rc.tmp", "stdout", "stderr", "t_start", "t_end", "setup.log"):
        (out / stale).unlink(missing_ok=True)
    script = command if isinstance(command, str) else shlex.join(command)
    (out / "cmd.sh").write_text(script + "\n")
    (out / "stage2.sh").write_text(_stage2(Path(cwd) if cwd else Path.cwd()))
    share = "security_model=none,multidevs=remap"
    guest_cache = cache_dir() / "guest-cache"
    guest_cache.mkdir(exist_ok=True)
    qemu = [
        QEMU,
        "-accel", "tcg",
        "-m", "1024",
        "-smp", "2",
        "-cpu", "max",
        "-nographic",
        "-no-reboot",
        "-nic", "none",
        "-kernel", str(image),
        "-initrd", str(initramfs),
        # The kernel's messages on the console: a slow boot shows how far it got.
        "-append", "console=ttyS0 loglevel=5 panic=-1 rdinit=/init",
        "-virtfs", f"local,path=/,mount_tag=hostroot,{share},readonly=on",
        "-virtfs", f"local,path={out},mount_tag=out,{share}",
        "-virtfs", f"local,path={guest_cache},mount_tag=cache,{share}",
        "-serial", f"file:{out / 'console.log'}",
        "-monitor", "none",
        "-display", "none",
    ]  # fmt: skip
    t0 = time.monotonic()
    timed_out = False
    (out / "console.log").unlink(missing_ok=True)
    watch = ConsoleWatch(out / "console.log", t0)
    proc = subprocess.Popen(
        qemu, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        _, qerr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        proc.kill()
        _, qerr = proc.communicate()
    wall = time.monotonic() - t0
    steps = watch.stop()

    def read(name: str) -> str:
        p = out / name
        return p.read_text(errors="replace") if p.exists() else ""

    rc_text = read("rc").strip()
    stderr = read("stderr")
    if timed_out:
        rc = 124
        stderr += (
            f"\nvm: timed out after {timeout:.0f} s, {last_step(steps)} "
            f"(console: {out / 'console.log'})\n"
        )
    elif rc_text.isdigit():
        rc = int(rc_text)
    else:
        rc = 125
        stderr += (
            f"\nvm: the command did not complete (qemu exit {proc.returncode}; "
            f"console: {out / 'console.log'})\n{qerr.decode(errors='replace')}"
        )
    setup = read("setup.log")
    if "failed" in setup:
        stderr = f"vm: {setup.strip()}\n" + stderr
    cmd_s = None
    with contextlib.suppress(ValueError):
        cmd_s = float(read("t_end")) - float(read("t_start"))
    return VmResult(rc, read("stdout"), stderr, out, wall, cmd_s, timed_out, steps)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="run-in-vm.sh",
        description="Run CMD inside a QEMU micro-VM with vcan0 up (see the file's header).",
    )
    ap.add_argument("--timeout", type=float, default=600.0, help="whole VM run, s (default 600)")
    ap.add_argument("--keep", action="store_true", help="keep the run directory and print it")
    ap.add_argument(
        "--cwd", default=None, help="working directory in the guest (default: this one)"
    )
    ap.add_argument("command", nargs=argparse.REMAINDER, help="the command and its arguments")
    args = ap.parse_args(argv)
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not cmd:
        ap.error("no command given")
    try:
        result = run_in_vm(cmd, timeout=args.timeout, cwd=Path(args.cwd) if args.cwd else None)
    except VmUnavailable as exc:
        print(f"run-in-vm: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(result.stdout)
    sys.stderr.write(result.stderr)
    cmd_s = f"{result.cmd_s:.1f} s" if result.cmd_s is not None else "?"
    boot_s = f"{result.boot_s:.1f} s" if result.boot_s is not None else "?"
    print(
        f"run-in-vm: exit {result.returncode}, VM {result.wall_s:.1f} s, boot {boot_s}, "
        f"command {cmd_s}",
        file=sys.stderr,
    )
    if args.keep:
        print(f"run-in-vm: run directory {result.out_dir}", file=sys.stderr)
    else:
        shutil.rmtree(result.out_dir, ignore_errors=True)
    return result.returncode


if __name__ == "__main__":
    sys.exit(main())
