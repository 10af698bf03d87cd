"""The precision choice: ``auto`` follows the hardware, ``on``/``off`` are honoured; the CPU fast paths keep the maths."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from training.config import preset_config
from training.models.gpt import attention_with_dropout, cpu_dropout
from training.precision import machine_info, resolve_precision


def _cpuinfo_flags() -> set[str]:
    with open("/proc/cpuinfo") as fh:
        for line in fh:
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    return set()


def test_auto_picks_bf16_exactly_where_this_cpu_runs_it_natively():
    chosen = resolve_precision("auto", torch.device("cpu"))
    native = bool({"amx_bf16", "avx512_bf16"} & _cpuinfo_flags())  # read independently of torch
    assert chosen.bf16 is native, chosen
    assert ("AMX-BF16" in chosen.reason or "AVX512-BF16" in chosen.reason) if native else "no native bf16" in chosen.reason
    info = machine_info(torch.device("cpu"), chosen)
    assert info["precision"] == chosen.name and info["threads"] >= 1 and info["cpu"]


@pytest.mark.parametrize("mode, bf16", [("on", True), ("off", False)])
def test_forcing_a_precision_is_honoured(mode, bf16):
    chosen = resolve_precision(mode, torch.device("cpu"))
    assert chosen.bf16 is bf16 and mode in chosen.reason


def test_unknown_precision_names_the_choices():
    with pytest.raises(ValueError, match="unknown bf16 mode 'half'; choose one of auto, on, off"):
        preset_config("tiny", bf16="half")


def test_cpu_dropout_keeps_one_minus_p_and_rescales():
    torch.manual_seed(0)
    x = torch.ones(2_000_000)
    y = cpu_dropout(x, 0.3)
    assert abs(float((y == 0).float().mean()) - 0.3) < 0.002
    assert torch.allclose(y[y != 0], torch.full_like(y[y != 0], 1 / 0.7))
    assert abs(float(y.mean()) - 1.0) < 0.005
    torch.manual_seed(1)
    a = cpu_dropout(x, 0.3)
    torch.manual_seed(1)
    assert torch.equal(a, cpu_dropout(x, 0.3)), "masks come from torch's seeded generator"


def test_written_out_attention_equals_sdpa_when_nothing_is_dropped():
    torch.manual_seed(0)
    q, k, v = (torch.randn(2, 3, 17, 8) for _ in range(3))
    expected = F.scaled_dot_product_attention(q, k, v, is_causal=True)
    # p this small rounds to a threshold that keeps every weight
    torch.testing.assert_close(attention_with_dropout(q, k, v, None, 1e-9), expected, rtol=1e-5, atol=1e-6)
    mask = torch.ones(17, 17, dtype=torch.bool).tril()
    mask[:, :3] = mask[:, :3] & (torch.arange(17)[:, None] < 3)  # queries past 3 may not see the first 3 keys
    masked = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    torch.testing.assert_close(attention_with_dropout(q, k, v, mask, 1e-9), masked, rtol=1e-5, atol=1e-6)
