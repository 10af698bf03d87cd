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


def test_the_packed_bf16_linear_gives_the_plain_bf16_calls_bits_and_survives_copies():
    """hardware.packed.Bf16Linear (the serving copy's and the expert's fast path's Linears) runs oneDNN's
    packed-weight kernel where torch has it; it must give exactly what F.linear gives on the bf16 weight
    at every row count, for strided inputs too, and a deep copy or a pickle must pack its weight again."""
    import copy
    import pickle

    from hardware import native_cpu_bf16
    from hardware.packed import Bf16Linear, packed_weights

    g = torch.Generator().manual_seed(0)
    for n_in, n_out in [(128, 384), (2304, 512), (139, 128)]:
        plain = torch.nn.Linear(n_in, n_out)
        with torch.no_grad():
            plain.weight.normal_(generator=g), plain.bias.normal_(generator=g)
        fast = Bf16Linear(plain)
        weight, bias = plain.weight.detach().bfloat16(), plain.bias.detach().bfloat16()
        with torch.inference_mode():
            for rows in (1, 3, 16, 176, 704):
                x = torch.randn(rows, n_in, generator=g)
                assert torch.equal(fast(x), F.linear(x.bfloat16(), weight, bias)), (n_in, n_out, rows)
            strided = torch.randn(2, 5, 2 * n_in, generator=g)[..., :n_in]
            assert torch.equal(fast(strided), F.linear(strided.bfloat16(), weight, bias))
            for twin in (copy.deepcopy(fast), pickle.loads(pickle.dumps(fast))):
                assert (twin.packed is None) == (fast.packed is None) and torch.equal(twin(x), fast(x))
        if native_cpu_bf16()[0]:  # where bf16 is native, the packed kernel is the one that runs
            assert fast.packed is not None and len(packed_weights(fast)) == 1 and packed_weights(fast)[0] is fast.packed
