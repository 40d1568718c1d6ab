"""Reduced precision and compiled hot paths: what the ``precision`` and ``compile`` settings do.

``precision="bf16"`` runs the matrix products of the world-model update, of imagination and of
the planner's rollouts in bfloat16 (``torch.autocast`` regions inside
[`WorldModelLoss`][mspp_torchrl.world_model.WorldModelLoss],
[`PruningActorsLoss`][mspp_torchrl.objectives.PruningActorsLoss] and the fused rollout of
[`MSPPPlanner`][mspp_torchrl.planners.MSPPPlanner]) and keeps in float32 what must stay
float32: the parameters and the optimiser state (autocast never changes them), the latents
carried from step to step, the KL and the other loss terms, the lambda-returns, the
actor-health metrics and the planner's scores, elite statistics and top-k. ``"fp32"`` (the
default) computes exactly what the code computed before the setting existed.

``compile=True`` wraps the per-step functions of those loops (one imagined step, one fused
planner step) in ``torch.compile``; the first calls of each new input shape compile (tens of
seconds on a CPU), later calls reuse the compiled code. See ``docs/guides/performance.md`` for
what each setting measured on a 2-core CPU.
"""

from __future__ import annotations

import contextlib
import os
import platform
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "PRECISIONS",
    "autocast",
    "check_precision",
    "compute_dtype",
    "cpu_features",
    "cpu_line",
    "maybe_compile",
    "native_bf16",
    "resolve_precision",
]

#: The supported precisions: float32 everywhere, or bfloat16 matrix products.
PRECISIONS = ("fp32", "bf16")

_DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def check_precision(precision: Any, name: str = "precision") -> str:
    """Returns ``precision`` if it is one of ``PRECISIONS`` (``"fp32"``, ``"bf16"``).

    Args:
        precision: the value to check.
        name: the argument's name in the error message.

    Raises:
        ValueError: any other value (the message names the argument and the value).

    Examples:
        >>> check_precision("bf16")
        'bf16'
        >>> check_precision("fp16")
        Traceback (most recent call last):
        ...
        ValueError: precision='fp16': choose one of 'fp32', 'bf16'
    """
    if not isinstance(precision, str) or precision not in PRECISIONS:
        choices = ", ".join(repr(p) for p in PRECISIONS)
        raise ValueError(f"{name}={precision!r}: choose one of {choices}")
    return precision


def compute_dtype(precision: str) -> torch.dtype:
    """The dtype of the matrix products of ``precision``.

    Examples:
        >>> compute_dtype("fp32"), compute_dtype("bf16")
        (torch.float32, torch.bfloat16)
    """
    return _DTYPES[check_precision(precision)]


def autocast(precision: str, device: torch.device | str) -> contextlib.AbstractContextManager:
    """``torch.autocast(device.type, dtype=torch.bfloat16)`` for ``"bf16"``, else a no-op.

    Inside a ``"bf16"`` region, torch's autocast runs the ops on its lower-precision list
    (``linear``, ``addmm``, ``bmm``, ``baddbmm``, convolutions, ...) in bfloat16 and leaves
    the others (elementwise maths, reductions) in the dtype of their inputs; the code around
    it casts what must stay float32 back with ``.float()`` (a no-op on a float32 tensor).

    Args:
        precision: ``"fp32"`` or ``"bf16"``.
        device: the device (or its type) of the computation.

    Examples:
        >>> x = torch.ones(2, 3)
        >>> with autocast("bf16", x.device):
        ...     (x @ x.T).dtype
        torch.bfloat16
        >>> with autocast("fp32", "cpu"):
        ...     (x @ x.T).dtype
        torch.float32
    """
    if check_precision(precision) == "fp32":
        return contextlib.nullcontext()
    device_type = device.type if isinstance(device, torch.device) else torch.device(device).type
    return torch.autocast(device_type, dtype=torch.bfloat16)


def maybe_compile(fn: Callable, enabled: bool) -> Callable:
    """``torch.compile(fn, dynamic=False)`` when ``enabled``, else ``fn`` itself.

    Static shapes: the hot loops call their step with the same shapes over and over, so one
    specialised graph per shape is compiled once (a new shape compiles again). An imagination
    step has one graph per number of deciding agents (and per start step), and each loss or
    planner in a process adds its own, so torch's default limit of 8 graphs per function is
    raised to 64 (past the limit torch would silently run the step eagerly).

    Examples:
        >>> f = lambda x: x + 1
        >>> maybe_compile(f, False) is f
        True
    """
    if not enabled:
        return fn
    import torch._dynamo

    config = torch._dynamo.config
    config.recompile_limit = max(config.recompile_limit, _RECOMPILE_LIMIT)
    return torch.compile(fn, dynamic=False)


_RECOMPILE_LIMIT = 64


def native_bf16(device: torch.device | str) -> bool:
    """Whether ``device`` multiplies bfloat16 matrices in hardware.

    CPU: AMX-BF16 tiles or AVX512-BF16 instructions (without them torch emulates bfloat16
    and it is slower than float32). CUDA: ``torch.cuda.is_bf16_supported()``.

    Examples:
        >>> isinstance(native_bf16("cpu"), bool)
        True
    """
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")  # private, so guarded
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


#: The CPU flags every speed figure is reported with (``/proc/cpuinfo`` names): bfloat16 is
#: native only with AMX-BF16 or AVX512-BF16, and emulated (slower than float32) without.
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu_features() -> dict[str, Any]:
    """The CPU a figure was measured on: model, logical CPUs and the flags of ``CPU_FLAGS``.

    Read from ``/proc/cpuinfo`` (Linux, what ``lscpu`` shows); elsewhere the model is
    ``platform.processor()`` and the flags are ``None`` (unknown). ``native_bf16`` is
    [`native_bf16`][mspp_torchrl.precision.native_bf16] on the CPU. Every benchmark prints
    it ([`cpu_line`][mspp_torchrl.precision.cpu_line]) and writes it to its JSON, and a run's
    ``summary.json`` holds it under ``cpu``.

    Examples:
        >>> info = cpu_features()
        >>> sorted(info)
        ['flags', 'logical_cpus', 'model', 'native_bf16']
        >>> sorted(info["flags"]) == sorted(CPU_FLAGS) or info["flags"] is None
        True
    """
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    fields: dict[str, str] = {}  # the first CPU's entries
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    present = set(fields["flags"].split()) if "flags" in fields else None
    return {"model": fields.get("model name") or platform.processor() or platform.machine(),
            "logical_cpus": os.cpu_count(),
            "flags": None if present is None else {name: name in present for name in CPU_FLAGS},
            "native_bf16": native_bf16("cpu")}


def cpu_line(info: dict[str, Any] | None = None) -> str:
    """One line for a benchmark's output: ``CPU: <model>, <n> logical CPUs; avx2 yes, ...``.

    Examples:
        >>> flags = dict.fromkeys(CPU_FLAGS, False) | {"avx2": True}
        >>> print(cpu_line({"model": "X", "logical_cpus": 2, "native_bf16": False,
        ...                 "flags": flags}))  # doctest: +NORMALIZE_WHITESPACE
        CPU: X, 2 logical CPUs; avx2 yes, avx512f no, avx512_bf16 no, amx_bf16 no,
        amx_tile no; native bf16 no
    """
    info = cpu_features() if info is None else info
    flags = info["flags"]
    shown = ("flags unknown" if flags is None else
             ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in flags.items()))
    return (f"CPU: {info['model']}, {info['logical_cpus']} logical CPUs; {shown}; native bf16 "
            f"{'yes' if info['native_bf16'] else 'no'}")


def resolve_precision(precision: str, device: torch.device | str, part: str = "update") -> str:
    """The precision a run's ``part`` computes in: ``"fp32"``/``"bf16"`` as given, or
    ``"auto"`` chosen per device and part.

    ``part`` is ``"update"`` (the world-model update and imagination) or ``"planner"`` (the
    planner's rollouts). ``"auto"`` is ``"bf16"`` for the update on a CPU with native
    bfloat16 matrix products ([`native_bf16`][mspp_torchrl.precision.native_bf16]) and
    ``"fp32"`` everywhere else, as measured on the 2-core Sapphire Rapids development machine
    at the ``cpu`` preset's sizes (``docs/guides/performance.md``): there bf16 made an update
    step 0.81x as long, but an acting step 1.5x as long (the planner's 100 candidates make
    matrices too small for bfloat16 to pay for its casts). On CUDA it is ``"fp32"``: the
    gain has not been measured yet (``benchmarks/gpu_check.sh`` measures it), and at these
    model sizes a GPU step is bound by kernel launches, which autocast does not remove (it
    adds cast kernels).

    Raises:
        ValueError: a precision other than ``"auto"``, ``"fp32"`` or ``"bf16"``, or an
            unknown part.

    Examples:
        >>> resolve_precision("fp32", "cpu")
        'fp32'
        >>> resolve_precision("auto", "cpu", "planner")
        'fp32'
        >>> resolve_precision("auto", "cpu") == ("bf16" if native_bf16("cpu") else "fp32")
        True
    """
    if part not in ("update", "planner"):
        raise ValueError(f"part={part!r}: choose 'update' or 'planner'")
    if precision == "auto":
        device = torch.device(device)
        native = device.type == "cpu" and native_bf16(device)
        return "bf16" if native and part == "update" else "fp32"
    return check_precision(precision)
