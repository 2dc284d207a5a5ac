"""Test-suite instrumentation (kept outside the project while measuring the old tree):
every JAX compilation (and its tracing and lowering, which the persistent cache does
not save) with the test that was running (PYTEST_CURRENT_TEST is
inherited by child processes), appended to $HMC_COMPILE_LOG. Handlers sit on two
leaf loggers with propagate off, so nothing reaches stderr or pytest's capture."""
import logging
import os
import time

_path = os.environ.get("HMC_COMPILE_LOG")
if _path:
    class _H(logging.Handler):
        def emit(self, record):
            msg = record.msg if isinstance(record.msg, str) else ""
            if not (msg.startswith(("Finished XLA compilation", "Finished tracing",
                                    "Finished jaxpr to MLIR"))
                    or "compilation cache hit" in msg or "COMPILATION CACHE MISS" in msg):
                return
            try:
                text = record.getMessage().splitlines()[0][:200]
            except Exception:
                return
            test = os.environ.get("PYTEST_CURRENT_TEST", "-")
            with open(_path, "a") as f:
                f.write(f"{time.time():.3f}\t{os.getpid()}\t{test}\t{text}\n")

    for _name in ("jax._src.dispatch", "jax._src.compiler"):
        _lg = logging.getLogger(_name)
        _lg.addHandler(_H())
        _lg.setLevel(logging.DEBUG)
        _lg.propagate = False
