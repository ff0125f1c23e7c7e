"""Device names for benchmark output (shared by the scripts in benchmarks/)."""

from __future__ import annotations

import platform


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (or platform's guess)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "cpu"


def gpu_name() -> str | None:
    """The first GPU's kind as JAX sees it, or None."""
    try:
        import jax

        d = [d for d in jax.devices() if d.platform == "gpu"]
        return d[0].device_kind if d else None
    except Exception:
        return None
