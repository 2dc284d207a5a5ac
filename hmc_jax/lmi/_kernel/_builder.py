"""The CPU kernel's shared library: what it is built for, its cache key, and a build
that is safe to run from many processes and safe to interrupt.

Target. The vector width (``HMC_KERNEL_LANES``, doubles per vector) follows the
instruction set the build targets, and the compiler is the one to ask: the predefined
macros of ``$CXX <march flags> -dM -E -x c++ /dev/null`` say what ``-march=native``
means on this machine (``__AVX512F__`` → 8 lanes, ``__AVX2__``/``__AVX__`` → 4,
``__SSE2__`` → 2, ``__ARM_NEON``/``__aarch64__`` → 2, else 2). A wider vector than the
registers costs: on an AVX2 machine 8 lanes run 3.3× slower than 4, and 2 lanes are
slower than 4. ``HMC_JAX_KERNEL_MARCH`` (e.g. ``"-mavx2 -mfma"``, ``"-msse2"``) and
``HMC_JAX_KERNEL_LANES`` (1, 2, 4, 8 or 16) override both (unset or empty: the
defaults), so that one machine can measure other widths.

Key. The library is named by a hash of everything that decides its bytes and whether
it runs here: the sources, jaxlib's version (its FFI headers), the compiler (resolved
path and ``--version``), the full flag list, the compiler's macro dump for the march
flags (the expansion of ``-march=native``, which differs between an AVX-512 and an AVX2
machine sharing a home folder), the CPU's feature flags (``/proc/cpuinfo``'s ``flags``
or ``Features`` line) and the machine type. The compiler probes run once per process.

Building. One process builds a key while the others wait on ``track_newton-<key>.lock``
(``fcntl.flock``) and then find the library. The compiler runs under
:mod:`._watchdog`, which kills its whole process group when
``HMC_JAX_KERNEL_BUILD_TIMEOUT`` (600 s) passes or when the building process dies, so
no compiler outlives a killed build. Output goes to temporaries
``track_newton-<key>.<pid>.tmp.so`` / ``.tmp.log`` (a later build removes those of dead
processes), the library is moved into place atomically, and only then is its checksum
written beside it (``.so.sha256``: size and sha256). Every load checks that sidecar
first: a library without one, or of another size or checksum (a truncated copy, a
disk that filled up, a file overwritten), is removed and rebuilt, never loaded (a
truncated shared object can kill the process with SIGBUS on first use). The compiler's
command and output are kept in ``track_newton-<key>.log``. A failed build (an error, a
timeout) is recorded in ``track_newton-<key>.failed`` (JSON); every later process falls
back at once with that reason until the key changes or :func:`ensure` is forced
(``hmc-jax info --build-kernel``). Failures are :class:`BuildError`, whose message is
the fallback reason.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from ...files import pid_alive
from . import _watchdog

try:  # POSIX: builds of a key serialised by a lock file
    import fcntl
except ImportError:  # elsewhere each process builds (the atomic moves still hold)
    fcntl = None

#: where the CPU's feature flags are read (tests point it at a file of their own)
CPUINFO = Path("/proc/cpuinfo")
SOURCE = Path(__file__).with_name("track_newton.cc")
HEADER = SOURCE.with_suffix(".h")
_WATCHDOG = Path(_watchdog.__file__)

# -ffp-contract=off: no fused multiply-adds the source does not write, so the results
# do not depend on the inliner (measured: with GCC's default contraction, a change to one
# function changed 93 % of a warm solve's gains at rounding level; without it, the same
# change was bit for bit neutral)
BASE_FLAGS = ("-O3", "-ffp-contract=off", "-fno-math-errno", "-std=c++17", "-shared", "-fPIC")
DEFAULT_MARCH = ("-march=native",)
LANES = (1, 2, 4, 8, 16)
#: (predefined macro, instruction set, lanes), widest first
ISAS = (("__AVX512F__", "avx512f", 8), ("__AVX2__", "avx2", 4), ("__AVX__", "avx", 4),
        ("__SSE2__", "sse2", 2), ("__ARM_NEON", "neon", 2), ("__aarch64__", "neon", 2))
DEFAULT_TIMEOUT = 600.0
PROBE_TIMEOUT = 60.0  # at most; a probe takes ~10 ms
COMPILERS = ("c++", "g++", "clang++")
RETRY = "`hmc-jax info --build-kernel` tries again"


class BuildError(RuntimeError):
    """Why the kernel cannot be built or loaded; the message is the fallback reason."""


@dataclass(frozen=True)
class Target:
    """One build of the kernel: compiler, flags, key and the files of that key.
    ``error``: why it cannot be built (no compiler, a bad setting, a failed probe)."""
    cache: Path
    compiler: tuple  # the compiler's command words (path as found, then CXX's extra words)
    compiler_path: str  # its resolved path ("" when none was found)
    compiler_version: str
    march: tuple
    isa: str | None
    lanes: int | None
    flags: tuple  # everything but the include folder, the source and the output
    timeout: float
    key: str
    error: str | None

    def file(self, suffix: str) -> Path:
        return self.cache / f"track_newton-{self.key}{suffix}"

    @property
    def library(self) -> Path:
        return self.file(".so")

    def command(self, out: Path) -> list:
        import jax

        # -isystem: the warnings of jaxlib's headers are not ours to read in the log
        return [*self.compiler, *self.flags, "-isystem", jax.ffi.include_dir(), str(SOURCE),
                "-o", str(out)]


def temporary(path: Path, suffix: str) -> Path:
    """``track_newton-<key>.<pid>.tmp<suffix>`` beside ``path``."""
    return path.with_name(f"{path.name.split('.')[0]}.{os.getpid()}.tmp{suffix}")


# ----------------------------------------------------------------------- the target


def cache_dir() -> Path:
    env = os.environ.get("HMC_JAX_KERNEL_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "hmc_jax" / "kernels"


def cpu_features(path: Path | None = None) -> str:
    """The ``flags`` (x86) or ``Features`` (ARM) line of ``/proc/cpuinfo`` (``""`` if none)."""
    try:
        text = Path(CPUINFO if path is None else path).read_text(errors="replace")
    except OSError:
        return ""
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        if sep and name.strip() in ("flags", "Features"):
            return f"{name.strip()}: {' '.join(value.split())}"
    return ""


def cache_key(*, source: bytes, header: bytes, jaxlib: str, compiler_path: str,
              compiler_version: str, flags, macros: str, cpu: str, machine: str) -> str:
    """16 hex digits of the sha256 over the build's identity (the module docstring)."""
    h = hashlib.sha256()
    for part in (source, header, jaxlib, compiler_path, compiler_version,
                 "\0".join(flags), macros, cpu, machine):
        h.update(part if isinstance(part, bytes) else part.encode())
        h.update(b"\0\0")
    return h.hexdigest()[:16]


def watched(cmd, timeout: float, **popen) -> subprocess.CompletedProcess:
    """Run ``cmd`` under the watchdog (killed with its process group after ``timeout``
    seconds or when this process dies); ``popen``: stdout, stderr, text… as for Popen."""
    if not sys.executable:
        raise BuildError("no Python interpreter to run the compiler's watchdog "
                         "(sys.executable is empty)")
    wd = subprocess.Popen([sys.executable, "-I", "-S", str(_WATCHDOG), str(os.getpid()),
                           repr(float(timeout)), "--", *cmd],
                          stdin=subprocess.DEVNULL, start_new_session=True, **popen)
    try:
        out, err = wd.communicate(timeout=timeout + 30)
    except BaseException:  # an interrupt, or a watchdog that hangs: its group goes too
        wd.terminate()  # the watchdog kills the command's group, then exits
        try:
            wd.wait(5)
        except subprocess.TimeoutExpired:
            wd.kill()
            wd.wait()
        raise
    return subprocess.CompletedProcess(wd.args, wd.returncode, out, err)


def _tail(text: str, n: int = 2000) -> str:
    return text[-n:].strip()


@lru_cache(maxsize=16)
def probe(compiler: tuple, march: tuple, timeout: float) -> tuple:
    """``(version line, sorted macro dump, error)`` of a compiler for ``march`` flags."""
    def ask(*args):
        try:
            done = watched([*compiler, *args], timeout, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, errors="replace")
        except OSError as exc:
            return None, f"{type(exc).__name__}: {exc}"
        if done.returncode == _watchdog.TIMED_OUT:
            return None, f"timed out after {timeout:g} s"
        if done.returncode != 0:
            return None, f"exit {done.returncode}: {_tail(done.stderr, 500)}".rstrip(": ")
        return done.stdout, None

    out, err = ask("--version")
    version = out.strip().splitlines()[0] if out and out.strip() else f"unknown ({err})"
    args = (*march, "-dM", "-E", "-x", "c++", os.devnull)
    out, err = ask(*args)
    if err is not None:
        return version, "", (f"the compiler probe `{shlex.join([*compiler, *args])}` "
                             f"failed ({err})")
    return version, "\n".join(sorted(out.splitlines())), None


def isa_of(macros: str) -> tuple:
    """``(instruction set, lanes)`` from a macro dump."""
    names = {line.split()[1] for line in macros.splitlines()
             if line.startswith("#define ") and len(line.split()) > 1}
    for macro, isa, lanes in ISAS:
        if macro in names:
            return isa, lanes
    return "generic", 2


def _find_compiler(cxx: str, path: str) -> tuple:
    """``(command words, error)``: ``$CXX`` (shell words; the first resolved on PATH),
    else the first of c++, g++, clang++ on PATH."""
    if cxx.strip():
        try:
            words = shlex.split(cxx)
        except ValueError as exc:
            return (), f"CXX={cxx!r} cannot be split into words ({exc})"
        exe = shutil.which(words[0], path=path)
        if exe is None:
            return (), (f"no C++ compiler: CXX={cxx!r} is not an executable file "
                        f"(nor a program on PATH)")
        return (exe, *words[1:]), None
    for name in COMPILERS:
        exe = shutil.which(name, path=path)
        if exe:
            return (exe,), None
    return (), "no C++ compiler: CXX is not set and PATH has no c++, g++ or clang++"


def _lanes(value: str) -> int | None:
    if not value.strip():
        return None
    try:
        lanes = int(value)
    except ValueError:
        lanes = None
    if lanes not in LANES:
        raise BuildError(f"ValueError: HMC_JAX_KERNEL_LANES={value!r}: allowed "
                         f"{', '.join(map(str, LANES))} (doubles per vector)")
    return lanes


def _timeout(value: str) -> float:
    if not value.strip():
        return DEFAULT_TIMEOUT
    try:
        seconds = float(value)
    except ValueError:
        seconds = -1.0
    if not seconds > 0:
        raise BuildError(f"ValueError: HMC_JAX_KERNEL_BUILD_TIMEOUT={value!r}: "
                         f"expected seconds > 0")
    return seconds


def target() -> Target:
    """The build the current environment asks for (probes cached per process)."""
    env = os.environ
    return _target(env.get("CXX", ""), env.get("PATH", os.defpath),
                   env.get("HMC_JAX_KERNEL_MARCH", ""), env.get("HMC_JAX_KERNEL_LANES", ""),
                   env.get("HMC_JAX_KERNEL_BUILD_TIMEOUT", ""), str(cache_dir()),
                   str(CPUINFO))


@lru_cache(maxsize=16)
def _target(cxx, path, march_env, lanes_env, timeout_env, cache, cpuinfo) -> Target:
    import jaxlib

    errors = []
    try:
        march = tuple(shlex.split(march_env)) if march_env.strip() else DEFAULT_MARCH
    except ValueError as exc:
        march = DEFAULT_MARCH
        errors.append(f"ValueError: HMC_JAX_KERNEL_MARCH={march_env!r}: {exc}")
    try:
        lanes, asked = _lanes(lanes_env), True
    except BuildError as exc:
        lanes, asked = None, False  # reported as unknown, not as the native width
        errors.append(str(exc))
    try:
        timeout = _timeout(timeout_env)
    except BuildError as exc:
        timeout = DEFAULT_TIMEOUT
        errors.append(str(exc))
    compiler, missing = _find_compiler(cxx, path)
    version, macros, isa = "", "", None
    if missing:
        errors.insert(0, missing)
    else:
        version, macros, failed = probe(compiler, march, min(timeout, PROBE_TIMEOUT))
        if failed:
            errors.insert(0, failed)
        else:
            isa, native = isa_of(macros)
            lanes = lanes or (native if asked else None)
    flags = (*BASE_FLAGS, *march) + ((f"-DHMC_KERNEL_LANES={lanes}",) if lanes else ())
    real = os.path.realpath(compiler[0]) if compiler else cxx
    key = cache_key(source=SOURCE.read_bytes(), header=HEADER.read_bytes(),
                    jaxlib=jaxlib.__version__, compiler_path=" ".join((real, *compiler[1:])),
                    compiler_version=version, flags=flags, macros=macros,
                    cpu=cpu_features(Path(cpuinfo)), machine=platform.machine())
    return Target(cache=Path(cache), compiler=compiler, compiler_path=real if compiler else "",
                  compiler_version=version, march=march, isa=isa, lanes=lanes, flags=flags,
                  timeout=timeout, key=key, error="; ".join(errors) or None)


def clear_caches() -> None:
    """Forget the probes and targets (a compiler installed since, another setting)."""
    probe.cache_clear()
    _target.cache_clear()


# ------------------------------------------------------------------- files of a key


def _write_atomic(path: Path, text: str) -> None:
    tmp = temporary(path, path.suffix)
    try:
        tmp.write_text(text)
        os.replace(tmp, path)  # another process sees the old file or the whole new one
    finally:
        tmp.unlink(missing_ok=True)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check(t: Target) -> str | None:
    """What is wrong with the cached library (None: it matches its checksum sidecar)."""
    lib, sidecar = t.library, t.file(".so.sha256")
    if not lib.exists():
        return "no library"
    try:
        meta = json.loads(sidecar.read_text())
        size, digest = int(meta["size"]), str(meta["sha256"])
    except FileNotFoundError:
        return f"{lib.name} has no checksum sidecar ({sidecar.name})"
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"its checksum sidecar {sidecar.name} is unreadable ({exc})"
    try:
        actual = lib.stat().st_size
        if actual != size:
            return f"{lib.name} has {actual} bytes, its sidecar says {size}"
        if _sha256(lib) != digest:
            return f"{lib.name} does not match its sha256 checksum"
    except OSError as exc:  # removed or replaced meanwhile
        return f"{lib.name} is unreadable ({exc})"
    return None


def failure(t: Target) -> str | None:
    """The reason a recorded failed build of this key gives (None: none recorded)."""
    path = t.file(".failed")
    try:
        record = json.loads(path.read_text())
        reason = str(record["reason"])
    except (FileNotFoundError, NotADirectoryError):
        return None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        reason = f"the record is unreadable ({exc})"
    return f"{reason} (a failed build, recorded in {path}; {RETRY})"


def _record(t: Target, reason: str, cmd, log: str) -> None:
    record = {"reason": reason, "key": t.key, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
              "command": shlex.join(cmd), "log_tail": _tail(log)}
    try:
        _write_atomic(t.file(".failed"), json.dumps(record, indent=1) + "\n")
    except OSError:  # the reason still reaches this process
        pass


def _remove_stale(t: Target) -> None:
    """Temporaries of this key left by processes that died while building."""
    prefix = f"track_newton-{t.key}."
    for path in t.cache.glob(f"{prefix}*.tmp*"):
        pid = path.name[len(prefix):].split(".")[0]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)):
            path.unlink(missing_ok=True)


def _unwritable(folder: Path, exc: OSError) -> BuildError:
    return BuildError(f"the kernel cache folder {folder} cannot be written "
                      f"({type(exc).__name__}: {exc.strerror or exc}); "
                      f"set HMC_JAX_KERNEL_CACHE to a writable folder")


@contextmanager
def _locked(t: Target):
    """Hold ``track_newton-<key>.lock``: one build of a key at a time on this host."""
    try:
        t.cache.mkdir(parents=True, exist_ok=True)
        lock = open(t.file(".lock"), "a")
    except OSError as exc:
        raise _unwritable(t.cache, exc) from None
    with lock:
        if fcntl is not None:
            fcntl.flock(lock, fcntl.LOCK_EX)
        yield


# -------------------------------------------------------------------------- building


def compile_to(t: Target, out: Path, log: Path | None = None, note: str = "") -> None:
    """Compile the kernel for ``t`` into ``out`` (moved into place whole); the command
    and the compiler's output go to ``log`` (kept), with ``note`` first. BuildError
    with the compiler's message (and the log's tail as ``.log``) if it fails."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if t.error:
        raise BuildError(t.error)
    tmp_out, tmp_log = temporary(out, ".so"), temporary(out, ".log")
    cmd = t.command(tmp_out)
    try:
        start = time.monotonic()
        with open(tmp_log, "w") as f:
            f.write(note + f"$ {shlex.join(cmd)}\n")
            f.flush()
            try:
                done = watched(cmd, t.timeout, stdout=f, stderr=subprocess.STDOUT)
            except OSError as exc:
                raise BuildError(f"the compiler's watchdog cannot be started "
                                 f"({type(exc).__name__}: {exc})") from None
            seconds = time.monotonic() - start
            f.write(f"# exit status {done.returncode} after {seconds:.1f} s\n")
        text = tmp_log.read_text(errors="replace")
        if log is not None:
            os.replace(tmp_log, log)
        if done.returncode == 0 and tmp_out.exists() and tmp_out.stat().st_size > 0:
            os.replace(tmp_out, out)  # atomic: another process sees no file or all of it
            return
        output = text.split("\n", 1 + note.count("\n"))[-1]
        if done.returncode == _watchdog.TIMED_OUT:
            reason = (f"the kernel build timed out after {t.timeout:g} s "
                      f"(HMC_JAX_KERNEL_BUILD_TIMEOUT) and was stopped")
        else:
            reason = (f"the kernel build `{shlex.join(cmd[:1])} …` failed (exit status "
                      f"{done.returncode}): {_message(output)}")
        exc = BuildError(reason + (f"; log: {log}" if log is not None else ""))
        exc.command, exc.log = cmd, output
        raise exc
    finally:
        tmp_out.unlink(missing_ok=True)
        tmp_log.unlink(missing_ok=True)


def _message(output: str) -> str:
    """The compiler's first error line (else its last line), one line, ≤ 300 characters."""
    lines = [ln.strip() for ln in output.splitlines()
             if ln.strip() and not ln.startswith("# exit status")]
    errors = [ln for ln in lines if "error" in ln.lower()]
    text = (errors or lines or ["no output"])[0]
    return text if len(text) <= 300 else text[:297] + "..."


def ensure(t: Target, force: bool = False) -> Path:
    """The verified library of ``t``, built if needed; BuildError says why not.
    ``force``: remove a failed-build record and the cached library, and build again."""
    if t.error:
        raise BuildError(t.error)
    if not force:
        if check(t) is None:
            return t.library
        if (reason := failure(t)) is not None:
            raise BuildError(reason)
    with _locked(t):  # the others wait here, then find the library or the record
        try:
            if force:
                for suffix in (".failed", ".so.sha256", ".so"):
                    t.file(suffix).unlink(missing_ok=True)
            problem = check(t)
            if problem is None:
                return t.library
            if (reason := failure(t)) is not None:
                raise BuildError(reason)
            _remove_stale(t)
            note = ""
            if problem != "no library":  # never loaded: removed, then rebuilt
                note = f"# rebuilt: the cached {problem}\n"
                t.file(".so.sha256").unlink(missing_ok=True)
                t.library.unlink(missing_ok=True)
            try:
                compile_to(t, t.library, t.file(".log"), note)
            except BuildError as exc:
                _record(t, str(exc), getattr(exc, "command", []), getattr(exc, "log", ""))
                raise BuildError(failure(t) or str(exc)) from None
            lib = t.library
            _write_atomic(t.file(".so.sha256"), json.dumps(
                {"size": lib.stat().st_size, "sha256": _sha256(lib)}) + "\n")
        except OSError as exc:
            raise _unwritable(t.cache, exc) from None
    return t.library
