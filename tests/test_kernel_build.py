"""Building the CPU kernel (``hmc_jax.lmi._kernel._builder``): every way a build can go
wrong ends in the pure-JAX fallback with a reason, never in a crash, a hung or orphaned
compiler, or a damaged library loaded.

Each case runs in a fresh Python process (``python -c``) with a cache folder of its own
(``HMC_JAX_KERNEL_CACHE``), so the module's per-process caches, a SIGBUS or a SIGKILL
cannot touch the pytest process. The compilers are fakes (bash scripts) except in one
real build, shared by the module (:func:`built`, ~15 s on 2 cores): a fake passes the
probes (``--version``, ``-dM -E``) on to the real compiler, so the target and the key
are the real ones, and on a compile it appends a line to a counter file and then does
what the case needs (hang, fail with a message, copy the real library). Processes are
found by a marker in the fake's path (``pgrep -f``), file locks in ``/proc/locks``.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from conftest import subprocess_env
from hmc_jax.lmi._kernel import _builder

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="uses /proc, process groups and bash")

REAL_CXX = shutil.which("c++") or shutil.which("g++")
needs_cxx = pytest.mark.skipif(REAL_CXX is None, reason="no C++ compiler on PATH")

STATUS = "import json; from hmc_jax.lmi import _kernel; print(json.dumps(_kernel.status()))"
CONTRACT = {"path", "reason", "lanes", "isa", "library", "key", "cache", "compiler", "flags"}
_CLEARED = ("CXX", "HMC_JAX_NO_KERNEL", "HMC_JAX_KERNEL_MARCH", "HMC_JAX_KERNEL_LANES",
            "HMC_JAX_KERNEL_BUILD_TIMEOUT", "HMC_JAX_KERNEL_CACHE")


def _env(cache: Path, **extra: str) -> dict:
    env = subprocess_env(HMC_JAX_KERNEL_CACHE=str(cache))
    for name in _CLEARED[:-1]:
        env.pop(name, None)
    env.update(extra)
    return env


def _python(code: str, env: dict, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=timeout)


def _status(cache: Path, code: str = STATUS, **extra: str) -> tuple:
    done = _python(code, _env(cache, **extra))
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1]), done


class Fake:
    """A fake compiler at ``<tmp>/fakecc-<hex>/c++``; ``behaviour`` (bash, with ``$out``
    the ``-o`` file) is what a compile does, and can be changed between processes (the
    key stays: it names the script, and the probes are the real compiler's)."""

    def __init__(self, tmp: Path, behaviour: str):
        self.marker = f"fakecc-{uuid.uuid4().hex}"
        self.dir = tmp / self.marker
        self.dir.mkdir()
        self.counter = self.dir / "compiles"
        self.path = self.dir / "c++"
        self.path.write_text(f"""#!/bin/bash
for a in "$@"; do case "$a" in --version|-dM) exec "{REAL_CXX}" "$@";; esac; done
echo "$$ $*" >> "{self.counter}"
out=""; prev=""; for a in "$@"; do [ "$prev" = "-o" ] && out="$a"; prev="$a"; done
source "{self.dir}/behaviour"
""")
        self.path.chmod(0o755)
        self.behave(behaviour)

    def behave(self, behaviour: str) -> None:
        (self.dir / "behaviour").write_text(behaviour + "\n")

    def compiles(self) -> int:
        return len(self.counter.read_text().splitlines()) if self.counter.exists() else 0

    def running(self) -> list:
        done = subprocess.run(["pgrep", "-f", self.marker], capture_output=True, text=True)
        return done.stdout.split()

    def kill_left(self) -> None:
        """SIGKILL what a failed test left running of this fake."""
        for pid in self.running():
            try:
                os.kill(int(pid), signal.SIGKILL)
            except ProcessLookupError:
                pass


HANG = 'printf partial > "$out"; for i in $(seq 600); do sleep 0.1; done'
FAIL = 'echo "fakecc: error: the disk is on fire" >&2; exit 1'


def _wait(condition, seconds: float = 60.0, what: str = "") -> None:
    end = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < end, f"waited {seconds} s for {what}"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One real build (the machine's compiler): its cache folder, status, library."""
    if REAL_CXX is None:
        pytest.skip("no C++ compiler on PATH")
    cache = tmp_path_factory.mktemp("built") / "kernels"
    status, _ = _status(cache)
    assert status["path"] == "ffi", status["reason"]
    return cache, status, Path(status["library"])


# ------------------------------------------------------------------- the target


@pytest.mark.parametrize("macros, isa, lanes", [
    ("#define __AVX512F__ 1\n#define __AVX2__ 1\n#define __SSE2__ 1", "avx512f", 8),
    ("#define __AVX2__ 1\n#define __AVX__ 1\n#define __SSE2__ 1", "avx2", 4),
    ("#define __AVX__ 1\n#define __SSE2__ 1", "avx", 4),
    ("#define __SSE2__ 1", "sse2", 2),
    ("#define __ARM_NEON 1\n#define __aarch64__ 1", "neon", 2),
    ("#define __aarch64__ 1", "neon", 2),
    ("#define __GNUC__ 12", "generic", 2)])
def test_the_lanes_follow_the_widest_instruction_set(macros, isa, lanes):
    assert _builder.isa_of(macros) == (isa, lanes)


@pytest.mark.slow  # 6-10 s: subprocesses, compiler probes, a timeout
@needs_cxx
def test_the_target_asks_the_compiler(tmp_path):
    """This machine's target (AVX2 without AVX-512: avx2, 4 lanes), ``-msse2``: sse2 with
    2 lanes, a lanes override, and a bad lanes value as the fallback reason (no build)."""
    code = """if 1:
        import json, os
        from hmc_jax.lmi._kernel import _builder
        out = {}
        for name, env in [("native", {}), ("sse2", {"HMC_JAX_KERNEL_MARCH": "-msse2"}),
                          ("lanes2", {"HMC_JAX_KERNEL_LANES": "2"})]:
            os.environ.update(env)
            t = _builder.target()
            out[name] = [t.isa, t.lanes, list(t.flags), t.key, t.error]
            for k in env:
                del os.environ[k]
        print(json.dumps(out))"""
    done = _python(code, _env(tmp_path / "cache"))
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.splitlines()[-1])
    assert all(v[4] is None for v in out.values()), out
    cpu = _builder.cpu_features()
    if " avx2" in cpu and " avx512f" not in cpu:
        assert out["native"][:2] == ["avx2", 4]
    assert f"-DHMC_KERNEL_LANES={out['native'][1]}" in out["native"][2]
    assert "-w" not in out["native"][2] and "-march=native" in out["native"][2]
    if platform.machine() in ("x86_64", "AMD64"):
        assert out["sse2"][:2] == ["sse2", 2] and "-msse2" in out["sse2"][2]
    assert out["lanes2"][:2] == [out["native"][0], 2]
    assert "-DHMC_KERNEL_LANES=2" in out["lanes2"][2]
    assert len({v[3] for v in out.values()}) == 3  # three keys
    status, _ = _status(tmp_path / "cache", HMC_JAX_KERNEL_LANES="3")
    assert status["path"] == "jax" and status["lanes"] is None
    assert "HMC_JAX_KERNEL_LANES='3'" in status["reason"]
    assert "1, 2, 4, 8, 16" in status["reason"]
    assert not (tmp_path / "cache").exists()  # nothing built, nothing written


@needs_cxx
def test_the_key_is_the_cpus_features(tmp_path):
    """The key changes with the cpuinfo ``flags`` line (AVX-512 or not) and with nothing
    else of cpuinfo (the model name comes first in the file: the old key read that
    line alone); the same file gives the same key."""
    base = "processor\t: 0\nmodel name\t: {model}\nflags\t\t: fpu sse2 avx avx2 {extra}\n"
    files = {}
    for name, model, extra in [("avx512", "A", "avx512f avx512bw"), ("avx2", "A", ""),
                               ("avx512_again", "A", "avx512f avx512bw"),
                               ("avx512_other_model", "B", "avx512f avx512bw")]:
        files[name] = tmp_path / f"{name}.cpuinfo"
        files[name].write_text(base.format(model=model, extra=extra) * 2)
    code = f"""if 1:
        import json
        from pathlib import Path
        from hmc_jax.lmi._kernel import _builder
        keys = {{}}
        for name, path in {json.dumps({k: str(v) for k, v in files.items()})}.items():
            _builder.CPUINFO = Path(path)
            keys[name] = _builder.target().key
        _builder.CPUINFO = Path({str(files["avx512"])!r})
        keys["avx512_later"] = _builder.target().key
        print(json.dumps(keys))"""
    done = _python(code, _env(tmp_path / "cache"))
    assert done.returncode == 0, done.stderr[-3000:]
    keys = json.loads(done.stdout.splitlines()[-1])
    assert keys["avx512"] != keys["avx2"]
    assert keys["avx512"] == keys["avx512_again"] == keys["avx512_later"]
    assert keys["avx512"] == keys["avx512_other_model"]
    assert _builder.cpu_features(files["avx2"]) == "flags: fpu sse2 avx avx2"


# --------------------------------------------------------------- no build possible


@pytest.mark.parametrize("cxx", ["/nonexistent/bin/c++", None])
def test_no_compiler_falls_back_with_the_reason(tmp_path, cxx):
    """No compiler: the reason says so; ``"auto"`` prints one notice per process on
    stderr (two calls: one line), ``"ffi"`` stops with the reason."""
    empty = tmp_path / "empty-bin"
    empty.mkdir()
    code = """if 1:
        import json
        from hmc_jax.lmi import _kernel
        assert _kernel.use("auto", "X.kernel") is False
        assert _kernel.use("auto", "X.kernel") is False
        try:
            _kernel.use("ffi", "X.kernel")
        except RuntimeError as exc:
            print("ffi:", exc)
        print(json.dumps(_kernel.status()))"""
    extra = {"PATH": str(empty)} | ({"CXX": cxx} if cxx else {})
    status, done = _status(tmp_path / "cache", code, **extra)
    assert status["path"] == "jax" and status["compiler"] == ""
    assert "no C++ compiler" in status["reason"]
    assert (cxx or "PATH has no c++") in status["reason"]
    notices = [ln for ln in done.stderr.splitlines()
               if ln.startswith("hmc_jax: the CPU LMI kernel is not in use (no C++ compiler")]
    assert len(notices) == 1 and notices[0].endswith("(hmc-jax info says more)"), done.stderr
    assert f"ffi: X.kernel = 'ffi' but the CPU kernel is not available: {status['reason']}" \
        in done.stdout


def test_no_kernel_asked_for_says_so_once(tmp_path):
    """HMC_JAX_NO_KERNEL is a fallback like the others: its one line names it (a variable
    left set in a shell is a slowdown the user should see)."""
    code = ("import json; from hmc_jax.lmi import _kernel; "
            "assert not _kernel.use('auto', 'X'); assert not _kernel.use('auto', 'Y'); "
            "print(json.dumps(_kernel.status()))")
    status, done = _status(tmp_path / "cache", code, HMC_JAX_NO_KERNEL="1")
    assert status["path"] == "jax" and status["reason"] == "HMC_JAX_NO_KERNEL is set"
    notices = [ln for ln in done.stderr.splitlines() if "not in use" in ln]
    assert notices == ["hmc_jax: the CPU LMI kernel is not in use (HMC_JAX_NO_KERNEL is set); "
                       "the LMI iteration runs in pure JAX, about 3-5x slower on a CPU "
                       "(hmc-jax info says more)"], done.stderr


@needs_cxx
@pytest.mark.parametrize("how", ["under a file", "read-only folder"])
def test_an_unwritable_cache_falls_back(tmp_path, how):
    """A cache folder that cannot be made or written: the reason names it, exit 0."""
    if how == "under a file":
        (tmp_path / "file").write_text("not a folder")
        cache = tmp_path / "file" / "kernels"
    else:
        if os.geteuid() == 0:
            pytest.skip("root writes into a chmod 555 folder")
        cache = tmp_path / "kernels"
        cache.mkdir()
        cache.chmod(0o555)
    status, done = _status(cache)
    assert status["path"] == "jax"
    assert f"the kernel cache folder {cache} cannot be written" in status["reason"]
    assert "Traceback" not in done.stderr


# ------------------------------------------------------------------- failed builds


@pytest.mark.slow  # 6-10 s: subprocesses, compiler probes, a timeout
@needs_cxx
def test_a_hanging_compiler_is_stopped_and_recorded(tmp_path):
    """A compile that hangs is killed after HMC_JAX_KERNEL_BUILD_TIMEOUT with all it
    started; the failure is recorded, and the next process falls back with it at once,
    without compiling."""
    fake = Fake(tmp_path, HANG)
    cache = tmp_path / "cache"
    env = {"CXX": str(fake.path), "HMC_JAX_KERNEL_BUILD_TIMEOUT": "2"}
    try:
        status, _ = _status(cache, **env)
        left = fake.running()
    finally:
        fake.kill_left()
    assert status["path"] == "jax"
    assert "timed out after 2 s (HMC_JAX_KERNEL_BUILD_TIMEOUT)" in status["reason"]
    assert left == []
    record = json.loads(Path(status["failed_record"]).read_text())
    assert set(record) == {"reason", "key", "time", "command", "log_tail"}
    assert record["key"] == status["key"] and "timed out" in record["reason"]
    assert str(fake.path) in record["command"]
    assert list(cache.glob("*.tmp*")) == []  # its half-written output is gone
    assert fake.compiles() == 1
    again, _ = _status(cache, **env)
    assert again["reason"] == status["reason"] and fake.compiles() == 1


@pytest.mark.slow  # 6-10 s: subprocesses, compiler probes, a timeout
@needs_cxx
def test_a_failing_compiler_is_recorded_until_the_key_changes(tmp_path):
    """A compiler error: the reason carries its message, the log keeps the command and
    the output, a second process does not compile again; other flags (another key) do."""
    fake = Fake(tmp_path, FAIL)
    cache = tmp_path / "cache"
    status, _ = _status(cache, CXX=str(fake.path))
    assert status["path"] == "jax"
    assert "fakecc: error: the disk is on fire" in status["reason"]
    assert status["failed_record"] and status["build_log"]
    log = Path(status["build_log"]).read_text()
    assert log.startswith(f"$ {fake.path} ") and "the disk is on fire" in log
    assert fake.compiles() == 1
    again, _ = _status(cache, CXX=str(fake.path))
    assert again["reason"] == status["reason"] and fake.compiles() == 1
    other, _ = _status(cache, CXX=str(fake.path), HMC_JAX_KERNEL_LANES="2")
    assert other["key"] != status["key"] and fake.compiles() == 2
    assert "the disk is on fire" in other["reason"]


@pytest.mark.slow  # 6-10 s: subprocesses, compiler probes, a timeout
@needs_cxx
def test_a_killed_build_leaves_no_compiler(tmp_path):
    """A process SIGKILLed while its compiler runs: the watchdog kills the compiler
    within a second or two, and the next build removes the dead process's temporaries."""
    fake = Fake(tmp_path, HANG)
    cache = tmp_path / "cache"
    proc = subprocess.Popen([sys.executable, "-c", STATUS], env=_env(cache, CXX=str(fake.path)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait(lambda: fake.compiles() == 1 and list(cache.glob(f"*.{proc.pid}.tmp.so")),
              what="the fake compiler to start")
        assert fake.running()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        _wait(lambda: fake.running() == [], 3.0, "the compiler to be killed")
    finally:
        proc.kill()
        proc.wait()
        fake.kill_left()
    stale = sorted(cache.glob(f"*.{proc.pid}.tmp.*"))
    assert [p.suffix for p in stale] == [".log", ".so"]
    fake.behave(FAIL)
    status, _ = _status(cache, CXX=str(fake.path))
    assert "the disk is on fire" in status["reason"]
    assert list(cache.glob("*.tmp*")) == [] and fake.compiles() == 2


# --------------------------------------------------------- builds with the real library


def test_a_build_keeps_its_log_and_checksum(built):
    cache, status, lib = built
    assert CONTRACT <= set(status) and status["failed_record"] is None
    assert lib.parent == cache and lib.name == f"track_newton-{status['key']}.so"
    assert status["isa"] and status["lanes"] in _builder.LANES
    assert f"-DHMC_KERNEL_LANES={status['lanes']}" in status["flags"]
    log = Path(status["build_log"]).read_text()
    assert log.startswith("$ ") and "# exit status 0" in log and " -w " not in log
    meta = json.loads(lib.with_name(lib.name + ".sha256").read_text())
    assert meta == {"size": lib.stat().st_size,
                    "sha256": hashlib.sha256(lib.read_bytes()).hexdigest()}
    assert list(cache.glob("*.tmp*")) == []


def _copying(tmp_path, lib: Path, first: str = "") -> Fake:
    return Fake(tmp_path, f'{first}cp "{lib}" "$out"')


def _target_of(monkeypatch, cache: Path, fake: Fake) -> _builder.Target:
    """The fake's target, computed here (probes only: nothing is loaded)."""
    for name in _CLEARED:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("CXX", str(fake.path))
    monkeypatch.setenv("HMC_JAX_KERNEL_CACHE", str(cache))
    return _builder.target()


@needs_cxx
@pytest.mark.parametrize("damage", ["truncated", "garbage", "no sidecar"])
def test_a_damaged_library_is_rebuilt_not_loaded(built, tmp_path, monkeypatch, damage):
    """A cached library that is not the one built (cut short, overwritten with bytes of
    the same size, or without its checksum) is removed and built again, then loaded."""
    _, _, real = built
    fake = _copying(tmp_path, real)
    cache = tmp_path / "cache"
    lib = _target_of(monkeypatch, cache, fake).library
    cache.mkdir()
    shutil.copy(real, lib)
    shutil.copy(real.with_name(real.name + ".sha256"), lib.with_name(lib.name + ".sha256"))
    data = real.read_bytes()
    if damage == "truncated":
        lib.write_bytes(data[:len(data) // 3])
    elif damage == "garbage":
        lib.write_bytes(os.urandom(len(data)))
    else:
        lib.with_name(lib.name + ".sha256").unlink()
    status, _ = _status(cache, CXX=str(fake.path))
    assert status["path"] == "ffi", status["reason"]
    assert status["library"] == str(lib) and fake.compiles() == 1
    assert lib.read_bytes() == data
    assert "# rebuilt: the cached" in Path(status["build_log"]).read_text()


@needs_cxx
def test_a_forced_build_retries_a_recorded_failure(built, tmp_path):
    """``build(force=True)`` (``hmc-jax info --build-kernel``) removes the record and
    builds: the kernel is in use again."""
    _, _, real = built
    fake = Fake(tmp_path, FAIL)
    cache = tmp_path / "cache"
    failed, _ = _status(cache, CXX=str(fake.path))
    assert failed["failed_record"]
    fake.behave(f'cp "{real}" "$out"')
    code = "import json; from hmc_jax.lmi import _kernel; print(json.dumps(_kernel.build(force=True)))"
    status, _ = _status(cache, code, CXX=str(fake.path))
    assert status["path"] == "ffi" and status["failed_record"] is None
    assert status["key"] == failed["key"] and fake.compiles() == 2


def _blocked_on_a_lock(pid: int) -> bool:
    """Whether ``pid`` waits for a file lock (``/proc/locks``: a ``->`` line)."""
    for line in Path("/proc/locks").read_text().splitlines():
        fields = line.split()
        if "->" in fields and str(pid) in fields:
            return True
    return False


@needs_cxx
def test_two_processes_build_once(built, tmp_path):
    """Two processes that need the same library: one compiles while the other waits on
    the key's lock, then finds the library; both run the kernel."""
    _, _, real = built
    go = tmp_path / "go"
    fake = _copying(tmp_path, real, f'while [ ! -e "{go}" ]; do sleep 0.05; done; ')
    cache = tmp_path / "cache"
    env = _env(cache, CXX=str(fake.path))
    procs = []
    try:
        procs.append(subprocess.Popen([sys.executable, "-c", STATUS], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        _wait(lambda: fake.compiles() == 1, what="the first compile")
        procs.append(subprocess.Popen([sys.executable, "-c", STATUS], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        _wait(lambda: _blocked_on_a_lock(procs[1].pid), what="the second process to wait")
        go.touch()
        outs = [p.communicate(timeout=120) for p in procs]
    finally:
        go.touch()
        for p in procs:
            p.kill()
            p.wait()
    for (out, err), p in zip(outs, procs):
        assert p.returncode == 0, err[-3000:]
        assert json.loads(out.splitlines()[-1])["path"] == "ffi"
    assert fake.compiles() == 1
