#!/usr/bin/env python3
"""Run a command where a Linux kernel ``vcan`` CAN interface is available.

Usage::

    python tests/vcan_vm.py [OPTIONS] [--] CMD [ARGS...]

If the host kernel supports SocketCAN + vcan, ``vcan0``/``vcan1`` are created and
brought up (root needed for creating them) and CMD runs directly on the host.

Otherwise (e.g. a CI kernel built without CAN) CMD runs inside a throw-away qemu
VM that boots Debian's stock kernel (which ships vcan/can-raw/can-bcm as modules)
under TCG software emulation.  The guest mounts the host's root filesystem
read-write over virtio-9p and chroots into it, so the same venv, work tree, PATH,
cwd and environment are seen inside.  The command's stdout+stderr are streamed
to this process's stdout (via a second serial port) and its exit status is
returned through a file in a temp dir on the shared filesystem.

Only the standard library is used, so this runs before any project dependency is
installed.  See tests/VCAN.md.
"""

from __future__ import annotations

import argparse
import errno
import gzip
import hashlib
import io
import lzma
import os
import re
import shlex
import shutil
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

ENV_IN_VM = "THRUSTALLOC_IN_VCAN_VM"
DEFAULT_CHANNELS = ("vcan0", "vcan1")
DEFAULT_TIMEOUT_S = 1200.0
DEFAULT_MEMORY_MB = 3072
DEFAULT_SMP = 2
# 9p mount options inside the guest. cache=loose lets the guest cache file data,
# metadata and dentries, which makes python imports over 9p several times faster
# than cache=none; the guest is the only writer during the run, so that is safe.
DEFAULT_9P_CACHE = "loose"
DEFAULT_9P_MSIZE = 512000
CANFD_MTU = 72

# Debian packages needed for the VM path, keyed by a file each one provides.
DEBIAN_PACKAGES = {
    "qemu-system-x86": "qemu-system-x86_64",
    "linux-image-amd64": "/boot/vmlinuz-*",
    "busybox-static": "/bin/busybox (statically linked)",
    "can-utils": "cansend/candump",
}

# Kernel modules the guest loads (dependencies are resolved from modules.dep).
GUEST_MODULES_REQUIRED = ("virtio_pci", "9pnet_virtio", "9p", "can", "can_raw", "can_bcm", "vcan")
GUEST_MODULES_OPTIONAL = ("can_gw", "can_isotp", "vxcan")

MSG_PREFIX = "vcan_vm:"


class VmError(RuntimeError):
    """A setup problem with a clear message for the user (exit code 2)."""


def _log(msg: str) -> None:
    print(f"{MSG_PREFIX} {msg}", file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- host vcan


def _af_can_works() -> bool:
    af_can = getattr(socket, "AF_CAN", None)
    can_raw = getattr(socket, "CAN_RAW", None)
    if af_can is None or can_raw is None:
        return False
    try:
        with socket.socket(af_can, socket.SOCK_RAW, can_raw):
            return True
    except OSError:
        return False


def vcan_ready(channel: str = "vcan0") -> bool:
    """True if ``channel`` exists, is up and a CAN_RAW socket can bind to it."""
    if not _af_can_works():
        return False
    sysfs = Path("/sys/class/net") / channel
    if not sysfs.exists():
        return False
    try:
        flags = int((sysfs / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return False
    if not flags & 0x1:  # IFF_UP
        return False
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
    except OSError:
        return False
    return True


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    ip = shutil.which("ip") or "/sbin/ip"
    return subprocess.run([ip, *args], capture_output=True, text=True, check=False)


def host_has_vcan() -> bool:
    """True if the running kernel can provide a vcan interface.

    That is: AF_CAN sockets work and either ``vcan0`` already exists, or a vcan link
    can be created (checked by creating and deleting a probe interface; needs root).
    """
    if not _af_can_works():
        return False
    if Path("/sys/class/net/vcan0").exists():
        return True
    if shutil.which("modprobe"):
        subprocess.run(["modprobe", "-q", "vcan"], capture_output=True, check=False)
    probe = "tavcanprobe"
    if _ip("link", "add", "dev", probe, "type", "vcan").returncode != 0:
        return False
    _ip("link", "delete", "dev", probe)
    return True


def ensure_host_vcan(channels: Sequence[str]) -> None:
    """Create (if needed) and bring up the vcan ``channels`` on the host."""
    for ch in channels:
        if not Path("/sys/class/net", ch).exists():
            r = _ip("link", "add", "dev", ch, "type", "vcan")
            if r.returncode != 0:
                raise VmError(f"cannot create {ch}: {r.stderr.strip()} (root needed)")
            _ip("link", "set", "dev", ch, "mtu", str(CANFD_MTU))
        if not vcan_ready(ch):
            r = _ip("link", "set", "dev", ch, "up")
            if r.returncode != 0 or not vcan_ready(ch):
                raise VmError(f"cannot bring {ch} up: {r.stderr.strip()} (root needed)")


# --------------------------------------------------------------------------- packages


def _is_static_elf(path: Path) -> bool:
    """True if ``path`` is an ELF executable without a PT_INTERP (dynamic loader)."""
    try:
        data = path.read_bytes()
    except OSError:
        return False
    if data[:4] != b"\x7fELF" or data[4] != 2:  # 64-bit only, enough for amd64
        return False
    endian = "<" if data[5] == 1 else ">"
    (phoff,) = struct.unpack_from(endian + "Q", data, 0x20)
    phentsize, phnum = struct.unpack_from(endian + "HH", data, 0x36)
    for i in range(phnum):
        (p_type,) = struct.unpack_from(endian + "I", data, phoff + i * phentsize)
        if p_type == 3:  # PT_INTERP
            return False
    return True


def _version_key(v: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", v))


def find_kernel(explicit: str | None = None) -> tuple[Path, Path]:
    """Return (vmlinuz, modules dir) of an installed kernel that ships vcan."""
    candidates: list[tuple[Path, Path]] = []
    if explicit:
        kpath = Path(explicit)
        if kpath.exists():  # a path to a vmlinuz
            ver = kpath.name.removeprefix("vmlinuz-")
        else:  # a version string
            ver, kpath = explicit, Path("/boot") / f"vmlinuz-{explicit}"
        candidates.append((kpath, Path("/lib/modules") / ver))
    else:
        for k in sorted(Path("/boot").glob("vmlinuz-*"), key=lambda p: _version_key(p.name), reverse=True):
            candidates.append((k, Path("/lib/modules") / k.name.removeprefix("vmlinuz-")))
    for kpath, mdir in candidates:
        if kpath.is_file() and os.access(kpath, os.R_OK) and (mdir / "modules.dep").is_file():
            dep = (mdir / "modules.dep").read_text()
            if re.search(r"(^|/)vcan\.ko", dep, re.MULTILINE):
                return kpath, mdir
    return Path(), Path()


def missing_packages() -> list[str]:
    missing = []
    if not shutil.which("qemu-system-x86_64"):
        missing.append("qemu-system-x86")
    if find_kernel()[0] == Path():
        missing.append("linux-image-amd64")
    if not _is_static_elf(Path("/bin/busybox")):
        missing.append("busybox-static")
    if not (shutil.which("cansend") and shutil.which("candump")):
        missing.append("can-utils")
    return missing


def ensure_packages(allow_install: bool) -> None:
    """Install the Debian packages the VM path needs, or explain how to."""
    missing = missing_packages()
    if not missing:
        return
    cmd = ["apt-get", "install", "-y", "--no-install-recommends", *missing]
    if not allow_install or os.geteuid() != 0 or not shutil.which("apt-get"):
        why = "--no-install given" if not allow_install else "not root / no apt-get"
        raise VmError(
            f"missing Debian packages: {' '.join(missing)} ({why}). Install them with:\n"
            f"    sudo apt-get update && sudo {' '.join(cmd)}"
        )
    _log(f"installing Debian packages: {' '.join(missing)}")
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    # stdout of apt goes to stderr so the command's own output stays clean
    if subprocess.run(cmd, env=env, stdout=sys.stderr, check=False).returncode != 0:
        _log("apt-get install failed, running apt-get update and retrying")
        subprocess.run(["apt-get", "update"], env=env, stdout=sys.stderr, check=False)
        if subprocess.run(cmd, env=env, stdout=sys.stderr, check=False).returncode != 0:
            raise VmError(f"apt-get install failed: {' '.join(cmd)}")
    still = missing_packages()
    if still:
        raise VmError(f"packages still missing after install: {' '.join(still)}")


# --------------------------------------------------------------------------- initramfs


def _mod_name(path: str) -> str:
    base = path.rsplit("/", 1)[-1]
    base = re.sub(r"\.ko(\.(xz|gz|zst))?$", "", base)
    return base.replace("-", "_")


def resolve_modules(moddir: Path, wanted: Iterable[str], optional: Iterable[str] = ()) -> list[Path]:
    """Module files to insmod, in dependency order, for ``wanted`` (+ ``optional``)."""
    deps: dict[str, tuple[str, list[str]]] = {}
    for line in (moddir / "modules.dep").read_text().splitlines():
        if ":" not in line:
            continue
        mod, _, rest = line.partition(":")
        deps[_mod_name(mod)] = (mod, rest.split())
    builtin: set[str] = set()
    bfile = moddir / "modules.builtin"
    if bfile.is_file():
        builtin = {_mod_name(x) for x in bfile.read_text().split()}

    order: list[Path] = []
    seen: set[str] = set()

    def visit(name: str) -> None:
        if name in seen:
            return
        seen.add(name)
        mod, dlist = deps[name]
        for d in dlist:
            visit(_mod_name(d))
        order.append(moddir / mod)

    for name in wanted:
        n = name.replace("-", "_")
        if n in deps:
            visit(n)
        elif n not in builtin:
            raise VmError(f"kernel module {name} not found in {moddir}")
    for name in optional:
        n = name.replace("-", "_")
        if n in deps:
            visit(n)
    return order


def _read_module(path: Path) -> bytes:
    data = path.read_bytes()
    if path.suffix == ".xz":
        return lzma.decompress(data)
    if path.suffix == ".gz":
        return gzip.decompress(data)
    if path.suffix == ".zst":
        zstd = shutil.which("zstd")
        if not zstd:
            raise VmError(f"{path} is zstd-compressed; install the 'zstd' package")
        return subprocess.run([zstd, "-dc", str(path)], capture_output=True, check=True).stdout
    return data


class _Cpio:
    """Minimal writer for the 'newc' cpio format the kernel unpacks as initramfs."""

    def __init__(self) -> None:
        self.buf = io.BytesIO()
        self.ino = 1

    def _entry(self, name: str, mode: int, data: bytes = b"", rdev: tuple[int, int] = (0, 0)) -> None:
        namez = name.encode() + b"\0"
        fields = [self.ino, mode, 0, 0, 1, 0, len(data), 0, 0, rdev[0], rdev[1], len(namez), 0]
        self.ino += 1
        self.buf.write(b"070701" + b"".join(b"%08X" % f for f in fields) + namez)
        self.buf.write(b"\0" * (-self.buf.tell() % 4))
        self.buf.write(data)
        self.buf.write(b"\0" * (-self.buf.tell() % 4))

    def dir(self, name: str) -> None:
        self._entry(name, stat.S_IFDIR | 0o755)

    def file(self, name: str, data: bytes, mode: int = 0o644) -> None:
        self._entry(name, stat.S_IFREG | mode, data)

    def symlink(self, name: str, target: str) -> None:
        self._entry(name, stat.S_IFLNK | 0o777, target.encode())

    def chardev(self, name: str, major: int, minor: int) -> None:
        self._entry(name, stat.S_IFCHR | 0o600, rdev=(major, minor))

    def finish(self) -> bytes:
        self._entry("TRAILER!!!", 0)
        self.buf.write(b"\0" * (-self.buf.tell() % 512))
        return self.buf.getvalue()


# The guest's /init (busybox sh, PID 1). Parameters come from the kernel command line:
#   ta_run=<host dir with guest.sh>  ta_9p=<9p mount options>  ta_ch=<vcan0,vcan1>
INIT_SCRIPT = r"""#!/bin/busybox sh
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
msg() { echo "vcan-vm: $*" > /dev/ttyS0; }
die() { msg "FATAL: $*"; sync; echo o > /proc/sysrq-trigger; poweroff -f; }
RUN= ; OPTS=trans=virtio ; CHANNELS=vcan0
for kv in $(cat /proc/cmdline); do
  case "$kv" in
    ta_run=*) RUN="${kv#ta_run=}" ;;
    ta_9p=*) OPTS="${kv#ta_9p=}" ;;
    ta_ch=*) CHANNELS="$(echo "${kv#ta_ch=}" | tr , ' ')" ;;
  esac
done
[ -n "$RUN" ] || die "no ta_run= on the kernel command line"
for m in $(cat /modules/order); do
  insmod "/modules/$m" || die "insmod $m failed"
done
R=/newroot
mount -t 9p -o "$OPTS" hostroot $R || die "mounting the host root over 9p ($OPTS) failed"
mount -t proc proc $R/proc || die "mount proc"
mount -t sysfs sysfs $R/sys || die "mount sysfs"
mount -t devtmpfs devtmpfs $R/dev || die "mount devtmpfs"
mkdir -p $R/dev/pts $R/dev/shm
mount -t devpts devpts $R/dev/pts
mount -t tmpfs tmpfs $R/dev/shm
ip link set dev lo up
for ch in $CHANNELS; do
  ip link add dev "$ch" type vcan || die "ip link add $ch type vcan failed"
  ip link set dev "$ch" mtu 72
  ip link set dev "$ch" up || die "ip link set $ch up failed"
done
hostname vcan-vm
stty -F /dev/ttyS1 raw -echo
exec 3>/dev/ttyS1
msg "guest ready, running command"
# the command sees a pipe (as in CI), not a tty; guest.sh writes the exit code itself
env -i /bin/chroot $R /bin/sh "$RUN/guest.sh" </dev/null 2>&1 | cat >&3
sync
msg "command finished"
echo o > /proc/sysrq-trigger
poweroff -f
"""


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "thrustalloc-vm"


def build_initramfs(kernel: Path, moddir: Path, cache: Path | None = None) -> Path:
    """Build (or reuse from the cache) the initramfs for ``kernel``; returns its path."""
    modules = resolve_modules(moddir, GUEST_MODULES_REQUIRED, GUEST_MODULES_OPTIONAL)
    busybox = Path("/bin/busybox")
    h = hashlib.sha256(INIT_SCRIPT.encode())
    for p in [busybox, kernel, *modules]:
        st = p.stat()
        h.update(f"{p}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    out_dir = (cache or _cache_root()) / f"{moddir.name}-{h.hexdigest()[:12]}"
    out = out_dir / "initramfs.cpio"
    if out.is_file():
        return out
    cpio = _Cpio()
    for d in ("bin", "dev", "proc", "sys", "newroot", "modules", "tmp"):
        cpio.dir(d)
    cpio.chardev("dev/console", 5, 1)
    cpio.chardev("dev/null", 1, 3)
    cpio.file("bin/busybox", busybox.read_bytes(), 0o755)
    cpio.symlink("bin/sh", "busybox")
    cpio.file("init", INIT_SCRIPT.encode(), 0o755)
    names = []
    for m in modules:
        name = re.sub(r"\.(xz|gz|zst)$", "", m.name)
        cpio.file(f"modules/{name}", _read_module(m))
        names.append(name)
    cpio.file("modules/order", ("\n".join(names) + "\n").encode())
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(f".tmp{os.getpid()}")
    tmp.write_bytes(cpio.finish())
    tmp.replace(out)
    return out


def boot_image(kernel: Path, moddir: Path, cache: Path | None = None) -> Path:
    """An uncompressed PVH-bootable vmlinux extracted from ``kernel`` (cached), else ``kernel``.

    Decompressing the xz bzImage inside the guest costs ~3.5 s under TCG; on the host it
    takes <1 s and qemu boots the ELF directly through its PVH entry point.
    """
    config = Path("/boot") / f"config-{moddir.name}"
    try:
        if "CONFIG_PVH=y" not in config.read_text():
            return kernel
    except OSError:
        return kernel
    st = kernel.stat()
    out = (cache or _cache_root()) / f"vmlinux-{moddir.name}-{st.st_size}-{st.st_mtime_ns}"
    if out.is_file():
        return out
    data = kernel.read_bytes()
    i = data.find(b"\xfd7zXZ\x00")
    if i < 0:
        return kernel
    try:
        elf = lzma.LZMADecompressor(format=lzma.FORMAT_XZ).decompress(data[i:])
    except lzma.LZMAError:
        return kernel
    if elf[:4] != b"\x7fELF":
        return kernel
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    tmp.write_bytes(elf)
    tmp.replace(out)
    return out


# --------------------------------------------------------------------------- VM run


def _run_dir() -> Path:
    """A private temp dir on the shared fs (not under paths the guest mounts over)."""
    base = tempfile.gettempdir()
    if base.startswith(("/dev", "/proc", "/sys")):
        base = "/tmp"
    return Path(tempfile.mkdtemp(prefix="thrustalloc-vm-", dir=base))


def _guest_script(cmd: Sequence[str], cwd: str, env: dict[str, str], rc_file: Path) -> str:
    lines = ["#!/bin/sh", "# generated by tests/vcan_vm.py; runs in the guest, chrooted into the host root"]
    for k, v in sorted(env.items()):
        if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", k):
            lines.append(f"export {k}={shlex.quote(v)}")
    lines.append(f"export {ENV_IN_VM}=1")
    # Temp files in the guest's own tmpfs: 9p cannot keep an unlinked-but-open file (what
    # tempfile.TemporaryFile, and so pytest's output capture, relies on), which vanished after ~10 s.
    lines.append("export TMPDIR=/dev/shm")
    lines.append("umask 022")
    q_cwd, q_rc = shlex.quote(cwd), shlex.quote(str(rc_file))
    lines.append(f"cd {q_cwd} || {{ echo vcan-vm: cannot cd to {q_cwd}; echo 126 > {q_rc}; exit; }}")
    lines.append(" ".join(shlex.quote(c) for c in cmd))
    lines.append(f"echo $? > {q_rc}")
    return "\n".join(lines) + "\n"


def _tail(path: Path, n: int = 40) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return "(no console log)"
    return "\n".join(text.replace("\r", "").splitlines()[-n:])


def run_in_vm(
    cmd: Sequence[str],
    *,
    timeout: float = DEFAULT_TIMEOUT_S,
    memory_mb: int = DEFAULT_MEMORY_MB,
    smp: int = DEFAULT_SMP,
    channels: Sequence[str] = DEFAULT_CHANNELS,
    accel: str = "tcg",
    cache_mode: str = DEFAULT_9P_CACHE,
    msize: int = DEFAULT_9P_MSIZE,
    kernel: str | None = None,
    verbose: bool = False,
    keep: bool = False,
    no_pvh: bool = False,
) -> int:
    """Boot the VM, run ``cmd`` inside and return its exit code."""
    qemu = shutil.which("qemu-system-x86_64")
    kpath, moddir = find_kernel(kernel)
    if not qemu or kpath == Path():
        raise VmError("qemu-system-x86_64 or a kernel with vcan in /boot + /lib/modules not found")
    t0 = time.monotonic()
    initrd = build_initramfs(kpath, moddir)
    image = kpath if no_pvh else boot_image(kpath, moddir)
    run = _run_dir()
    rc_file = run / "rc"
    console = run / "console.log"
    env = dict(os.environ)
    (run / "guest.sh").write_text(_guest_script(cmd, os.getcwd(), env, rc_file))
    opts = f"trans=virtio,version=9p2000.L,msize={msize},cache={cache_mode}"
    append = (
        "console=ttyS0 panic=-1 quiet loglevel=3 rdinit=/init mitigations=off tsc=reliable "
        f"ta_run={run} ta_9p={opts} ta_ch={','.join(channels)}"
    )
    if verbose:
        append = append.replace(" quiet loglevel=3", "")
    argv = [
        qemu,
        "-machine", "pc", "-accel", accel,
        "-cpu", "max" if accel.split(",")[0] == "tcg" else "host",
        "-smp", str(smp),
        "-m", f"{memory_mb}M",
        "-nodefaults", "-no-user-config", "-nographic", "-no-reboot",
        "-monitor", "none",
        "-kernel", str(image),
        "-initrd", str(initrd),
        "-append", append,
        "-virtfs", "local,path=/,mount_tag=hostroot,security_model=passthrough,multidevs=remap,id=hostroot",
        # ttyS0: kernel console + init messages -> log file (stderr with --verbose)
        "-chardev", f"file,id=con,path={'/dev/stderr' if verbose else console}",
        "-serial", "chardev:con",
        # ttyS1: the command's stdout+stderr -> our stdout, streamed
        "-chardev", "stdio,id=out,signal=off",
        "-serial", "chardev:out",
    ]  # fmt: skip
    _log(f"booting {kpath.name} in qemu ({accel}, {smp} cpu, {memory_mb} MiB); run dir {run}")
    sys.stdout.flush()
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL)
    try:
        qrc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        _log(f"TIMEOUT: the VM did not finish within {timeout:.0f} s; killed it (run dir {run} kept).")
        _log("last console lines:\n" + _tail(console))
        return 124
    except KeyboardInterrupt:
        proc.kill()
        proc.wait()
        raise
    finally:
        elapsed = time.monotonic() - t0
    try:
        rc_text = rc_file.read_text().strip()
    except OSError:
        rc_text = ""
    if not rc_text.isdigit():
        _log(f"ERROR: the guest did not report an exit code (qemu exit {qrc}, {elapsed:.1f} s).")
        _log(f"console log {console} (run dir kept), last lines:\n" + _tail(console))
        return 125
    if not keep:
        shutil.rmtree(run, ignore_errors=True)
    rc = int(rc_text)
    _log(f"command exited with {rc} in the VM ({elapsed:.1f} s incl. boot)")
    return rc


def run_on_host(cmd: Sequence[str], channels: Sequence[str]) -> int:
    ensure_host_vcan(channels)
    _log(f"host kernel has vcan ({', '.join(channels)} up); running the command directly")
    try:
        return subprocess.run(list(cmd), check=False).returncode
    except FileNotFoundError as e:
        _log(f"ERROR: {e}")
        return 127


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Run CMD with vcan0/vcan1 available: directly if the host kernel has vcan, "
        "else inside a qemu VM sharing the host root filesystem.",
        usage="%(prog)s [options] [--] CMD [ARGS...]",
    )
    env_timeout = os.environ.get("THRUSTALLOC_VM_TIMEOUT")
    p.add_argument(
        "--timeout",
        type=float,
        default=float(env_timeout or DEFAULT_TIMEOUT_S),
        help="hard limit in seconds for the whole VM run (default %(default)s, env THRUSTALLOC_VM_TIMEOUT)",
    )
    p.add_argument(
        "--memory",
        type=int,
        default=int(os.environ.get("THRUSTALLOC_VM_MEMORY") or DEFAULT_MEMORY_MB),
        help="guest memory in MiB (default %(default)s, env THRUSTALLOC_VM_MEMORY)",
    )
    p.add_argument(
        "--smp",
        type=int,
        default=int(os.environ.get("THRUSTALLOC_VM_SMP") or DEFAULT_SMP),
        help="guest CPUs (default %(default)s, env THRUSTALLOC_VM_SMP)",
    )
    p.add_argument("--channels", default=",".join(DEFAULT_CHANNELS), help="vcan interfaces to create")
    p.add_argument(
        "--accel",
        default=os.environ.get("THRUSTALLOC_VM_ACCEL", "tcg"),
        help="qemu accelerator (tcg; kvm was seen to hang on CI)",
    )
    p.add_argument(
        "--9p-cache",
        dest="cache_mode",
        default=DEFAULT_9P_CACHE,
        choices=["none", "loose", "mmap"],
        help="9p cache mode in the guest",
    )
    p.add_argument("--msize", type=int, default=DEFAULT_9P_MSIZE, help="9p msize")
    p.add_argument("--kernel", help="kernel version or vmlinuz path (default: newest with vcan)")
    p.add_argument("--force-vm", action="store_true", help="use the VM even if the host has vcan")
    p.add_argument("--no-install", action="store_true", help="never apt-get install missing packages")
    p.add_argument("--no-pvh", action="store_true", help="boot the compressed bzImage (slower)")
    p.add_argument("--keep", action="store_true", help="keep the run dir (guest.sh, console.log)")
    p.add_argument("-v", "--verbose", action="store_true", help="show the guest kernel console on stderr")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="command to run")
    args = p.parse_args(argv)
    cmd = list(args.cmd)
    if cmd and cmd[0] == "--":
        cmd = cmd[1:]
    if not cmd:
        p.error("no command given")
    channels = [c for c in args.channels.split(",") if c]
    try:
        if os.environ.get(ENV_IN_VM) == "1" or (not args.force_vm and host_has_vcan()):
            return run_on_host(cmd, channels)
        _log("host kernel has no vcan; running the command in a qemu VM")
        ensure_packages(allow_install=not args.no_install)
        return run_in_vm(
            cmd,
            timeout=args.timeout,
            memory_mb=args.memory,
            smp=args.smp,
            channels=channels,
            accel=args.accel,
            cache_mode=args.cache_mode,
            msize=args.msize,
            kernel=args.kernel,
            verbose=args.verbose,
            keep=args.keep,
            no_pvh=args.no_pvh,
        )
    except VmError as e:
        _log(f"ERROR: {e}")
        return 2
    except OSError as e:
        if e.errno == errno.ENOENT:
            _log(f"ERROR: {e}")
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
