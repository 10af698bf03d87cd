"""The machine a run trains on, and the precision chosen for it.

``bf16`` is ``auto``, ``on`` or ``off``. ``auto`` picks bf16 autocast only where the hardware
runs it natively: a CUDA device that supports bf16, or a CPU with AMX-BF16 or AVX512-BF16. On
any other CPU (an AVX2-only EPYC, say) bf16 is emulated in software and a cpu-preset step took
36-42 s against 3.3 s in fp32, so ``auto`` chooses fp32 there. The choice and its reason are
logged and stored with the run.
"""

from __future__ import annotations

import dataclasses
import functools
import platform

import torch

from training.config import BF16_MODES


@dataclasses.dataclass(frozen=True)
class Precision:
    bf16: bool
    reason: str

    @property
    def name(self) -> str:
        return "bf16" if self.bf16 else "fp32"


@functools.lru_cache(maxsize=1)
def cpu_features() -> dict:
    """What torch's cpuinfo says of this CPU (empty where this torch build does not expose it)."""
    try:
        return dict(torch._C._cpu._get_cpu_capability())
    except (AttributeError, RuntimeError):
        return {}


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def native_cpu_bf16() -> tuple[bool, str]:
    feats = cpu_features()
    if feats.get("amx_bf16"):
        return True, "CPU has AMX-BF16"
    if feats.get("avx512_bf16"):
        return True, "CPU has AVX512-BF16"
    capability = torch.backends.cpu.get_cpu_capability()
    return False, f"CPU has no native bf16 (capability {capability}: no AMX-BF16, no AVX512-BF16)"


def resolve_precision(bf16: str, device: torch.device) -> Precision:
    """``auto`` -> native bf16 or fp32; ``on``/``off`` are honoured as given."""
    if bf16 not in BF16_MODES:
        raise ValueError(f"unknown bf16 mode {bf16!r}; choose one of {', '.join(BF16_MODES)}")
    if bf16 == "on":
        return Precision(True, "bf16=on was asked for")
    if bf16 == "off":
        return Precision(False, "bf16=off was asked for")
    if device.type == "cuda":
        ok = torch.cuda.is_bf16_supported()
        return Precision(ok, f"CUDA device {'supports' if ok else 'does not support'} bf16")
    native, why = native_cpu_bf16()
    return Precision(native, why)


def machine_info(device: torch.device, precision: Precision | None = None) -> dict:
    """What a result should say about where it was made."""
    info = {
        "cpu": _cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "amx_bf16": bool(cpu_features().get("amx_bf16")),
        "avx512_bf16": bool(cpu_features().get("avx512_bf16")),
        "threads": torch.get_num_threads(),
        "device": str(device),
        "torch": torch.__version__,
    }
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    if precision is not None:
        info["precision"] = precision.name
        info["precision_reason"] = precision.reason
    return info
