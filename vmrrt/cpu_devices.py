"""The CPU as several JAX devices, one per core, asked for when vmrrt is imported before JAX.

The batch planner shards its slots over the local devices (``vmrrt.model_free.planner.batch``): on a
CPU of one JAX device a batch runs its plans one after the other and XLA spreads each round's
operations over the cores (1.5 cores busy on average on the 2-core CI machine); with one device per
core every core runs plans of its own. Single plans, the estimators and the servo run on the first
device as before.

  VMRRT_CPU_DEVICES unset   the cores this process may use, rounded down to a power of two
  VMRRT_CPU_DEVICES=N       N devices (N >= 1; 1: one device, JAX's default)

XLA reads its flags once, when JAX starts its CPU backend: nothing changes where JAX was imported
before vmrrt, or where ``XLA_FLAGS`` already sets ``--xla_force_host_platform_device_count``. The flag
concerns the CPU alone; on a GPU machine the GPUs stay the default devices.
"""

from __future__ import annotations

import os
import sys

ENV = "VMRRT_CPU_DEVICES"
FLAG = "--xla_force_host_platform_device_count"


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def wanted() -> int:
    """The device count ``VMRRT_CPU_DEVICES`` asks for (unset: the cores, rounded down to a power of two)."""
    value = os.environ.get(ENV, "").strip()
    if not value:
        return 1 << (cores().bit_length() - 1)
    try:
        n = int(value)
    except ValueError:
        raise ValueError(f"{ENV} must be a whole number of devices >= 1, got {value!r}") from None
    if n < 1:
        raise ValueError(f"{ENV} must be a whole number of devices >= 1, got {value!r}")
    return n


def configure() -> int | None:
    """Adds ``FLAG=wanted()`` to ``XLA_FLAGS`` if JAX is not imported yet and no count is set there; returns
    the count asked for, None where it left XLA alone (JAX imported, a count already set, or one device)."""
    n = wanted()
    flags = os.environ.get("XLA_FLAGS", "")
    if n == 1 or "jax" in sys.modules or FLAG in flags:
        return None
    os.environ["XLA_FLAGS"] = f"{flags} {FLAG}={n}".strip()
    return n


__all__ = ["ENV", "FLAG", "configure", "cores", "wanted"]
