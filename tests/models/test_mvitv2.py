"""MViTv2 backbone: timm parity (s, b, l; N = 0 and N = 1), prefix-token properties, dtypes,
torch.compile, configuration errors and checkpoint loading (timm and facebookresearch layouts)."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import timm
import torch
from timm.models.mvitv2 import MultiScaleVit, MultiScaleVitCfg, checkpoint_filter_fn

from pvit6d.models.foreign_keys import (
    CheckpointFormatError,
    CheckpointNotFoundError,
    fb_to_timm_keys,
    load_pretrained,
    read_state_dict,
)
from pvit6d.models.mvitv2 import (
    VARIANTS,
    ConfigError,
    InputSizeError,
    MViTv2Config,
    PrefixTokenError,
    build_backbone,
)

REPO = Path(__file__).resolve().parents[2]
TIMM_NAMES = {"s": "mvitv2_small", "b": "mvitv2_base", "l": "mvitv2_large", "t": "mvitv2_tiny"}


def without_head(state_dict: dict) -> dict:
    return {k: v for k, v in state_dict.items() if not k.startswith("head.")}


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ---------------------------------------------------------------- configuration


def test_variants_are_the_mvitv2_paper_configurations():
    expected = {  # embed, depths, heads at stage 0, expand_attn  (MViTv2 paper, Table 1 / timm)
        "t": (96, (1, 2, 5, 2), 1, True),
        "s": (96, (1, 2, 11, 2), 1, True),
        "b": (96, (2, 3, 16, 3), 1, True),
        "l": (144, (2, 6, 36, 4), 2, False),
    }
    for name, (embed, depths, heads, expand) in expected.items():
        cfg = VARIANTS[name]
        assert (cfg.embed_dim, cfg.depths, cfg.num_heads, cfg.expand_attn) == (embed, depths, heads, expand)
        assert cfg.stage_dims == tuple(embed * 2**i for i in range(4))
        assert cfg.stage_heads == tuple(heads * 2**i for i in range(4))
        assert cfg.stage_strides == ((1, 4), (2, 2), (2, 1), (2, 1))  # q stride per stage start, adaptive kv
        assert cfg.pool_kernel == (3, 3) and cfg.rel_pos and cfg.residual_pooling and cfg.img_size == 224


@pytest.mark.parametrize("variant", ["t", "s", "b", "l"])
def test_parameter_names_and_counts_equal_timm(variant):
    with torch.device("meta"):
        ours = build_backbone(variant)
        ref = timm.create_model(TIMM_NAMES[variant])
    ref_shapes = {k: v.shape for k, v in without_head(ref.state_dict()).items()}
    assert {k: v.shape for k, v in ours.state_dict().items()} == ref_shapes
    count = n_params(ours)
    print(f"{variant}: {count / 1e6:.3f} M parameters (timm {TIMM_NAMES[variant]} without head)")
    assert count == sum(v.numel() for v in without_head(ref.state_dict()).values())


def test_overrides_replace_fields_and_unknown_fields_fail():
    backbone = build_backbone("xxs", img_size=64, depths=(1, 1, 1, 1))
    assert backbone.config.img_size == 64 and backbone.config.depths == (1, 1, 1, 1)
    with pytest.raises(ConfigError, match=r"unknown MViTv2Config field.*'embed_dims'"):
        build_backbone("s", embed_dims=64)
    with pytest.raises(ConfigError, match="unknown MViTv2 variant 'huge'"):
        build_backbone("huge")
    with pytest.raises(ConfigError, match="does not divide"):
        build_backbone("s", img_size=200)
    with pytest.raises(ConfigError, match="num_prefix_tokens must be >= 1"):
        build_backbone("xxs", scca="attn-q")
    with pytest.raises(ConfigError, match="scca='attn-k'"):
        build_backbone("xxs", num_prefix_tokens=1, scca="attn-k")


def test_config_json_round_trip():
    import json

    cfg = VARIANTS["l"].replace(num_prefix_tokens=3, scca="attn-q")
    again = MViTv2Config.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg and isinstance(again.depths, tuple)
    with pytest.raises(ConfigError, match="unknown"):
        MViTv2Config.from_dict({**cfg.to_dict(), "colour": 1})


def test_input_and_prefix_errors():
    backbone = build_backbone("xxs", num_prefix_tokens=2, img_size=64)
    images = torch.randn(2, 3, 64, 64)
    with pytest.raises(InputSizeError, match=r"\(B, 3, 64, 64\)"):
        backbone.forward_features(torch.randn(2, 3, 96, 96), torch.zeros(2, 32))
    with pytest.raises(PrefixTokenError, match="needs 2 prefix tokens"):
        backbone.forward_features(images)
    with pytest.raises(PrefixTokenError, match=r"\(2, 2, 32\) or \(2, 32\)"):
        backbone.forward_features(images, torch.zeros(2, 3, 32))
    with pytest.raises(PrefixTokenError, match="num_prefix_tokens=0"):
        build_backbone("xxs", img_size=64).forward_features(images, torch.zeros(1, 32))


# ---------------------------------------------------------------- timm parity


def _parity(variant: str, batch: int, img_size: int | None = None) -> float:
    kwargs = {} if img_size is None else {"img_size": img_size}
    ref = timm.create_model(TIMM_NAMES[variant], **kwargs).eval()
    with torch.device("meta"):
        ours = build_backbone(variant, **kwargs)
    ours.load_state_dict(without_head(ref.state_dict()), strict=True, assign=True)
    ours.eval()
    size = img_size or 224
    images = torch.randn(batch, 3, size, size)
    with torch.no_grad():
        expected, got = ref.forward_features(images), ours.forward_features(images)
    assert got.shape == expected.shape
    return (got - expected).abs().max().item()


def test_small_matches_timm_forward_features():
    torch.manual_seed(0)
    ref = timm.create_model("mvitv2_small").eval()
    ours = build_backbone("s").eval()
    ours.load_state_dict(without_head(ref.state_dict()), strict=True)  # the ordinary path, no assign
    images = torch.randn(2, 3, 224, 224)
    with torch.no_grad():
        expected, got = ref.forward_features(images), ours.forward_features(images)
    assert got.shape == expected.shape == (2, 49, 768)
    assert (got - expected).abs().max().item() <= 1e-4


def test_base_matches_timm_forward_features():
    torch.manual_seed(1)
    assert _parity("b", batch=1) <= 1e-4


def test_large_matches_timm_forward_features():
    """Large at a reduced input (same blocks and expand-in-MLP, smaller rel-pos tables) to stay fast."""
    torch.manual_seed(2)
    assert _parity("l", batch=1, img_size=64) <= 1e-4


def test_one_prefix_token_matches_timm_cls_model():
    torch.manual_seed(3)
    ref = timm.create_model("mvitv2_small_cls").eval()
    sd = without_head(ref.state_dict())
    cls_token = sd.pop("cls_token")
    with torch.device("meta"):
        ours = build_backbone("s", num_prefix_tokens=1)
    ours.load_state_dict(sd, strict=True, assign=True)
    images = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        expected = ref.forward_features(images)
        got = ours.eval().forward_features(images, cls_token[0])
    assert got.shape == expected.shape == (1, 50, 768)
    assert (got - expected).abs().max().item() <= 1e-4


# ---------------------------------------------------------------- prefix-token properties (N = 3)


def randomise(module: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Weights of unit-gain scale (the 0.02 init makes token interactions ~1e-6) for property tests."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            fan_in = p[0].numel() if p.ndim > 1 else 1
            scale = 0.1 if p.ndim == 1 or "rel_pos" in name else fan_in**-0.5
            p.copy_(torch.randn(p.shape, generator=g) * scale + (1.0 if name.endswith("norm1.weight") else 0.0))
    return module


def _small(**overrides) -> torch.nn.Module:
    torch.manual_seed(0)
    return randomise(build_backbone("xxs", img_size=64, **overrides)).eval()


def test_prefix_permutation_permutes_outputs_and_leaves_patches_unchanged():
    backbone = _small(num_prefix_tokens=3)
    images = torch.randn(2, 3, 64, 64)
    prefix = torch.randn(2, 3, 32)
    perm = torch.tensor([2, 0, 1])
    with torch.no_grad():
        out = backbone.forward_features(images, prefix)
        out_perm = backbone.forward_features(images, prefix[:, perm])
    assert out.shape == (2, 3 + 2 * 2, 256)
    torch.testing.assert_close(out_perm[:, :3], out[:, :3][:, perm], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out_perm[:, 3:], out[:, 3:], atol=1e-5, rtol=1e-5)
    # ... and the prefix tokens do influence the patches (they are attended to).
    with torch.no_grad():
        other = backbone.forward_features(images, torch.randn(2, 3, 32))  # (+const would be normed away)
    assert (other[:, 3:] - out[:, 3:]).abs().max() > 1e-3


def test_shared_prefix_tokens_broadcast_over_the_batch():
    backbone = _small(num_prefix_tokens=3)
    images = torch.randn(2, 3, 64, 64)
    prefix = torch.randn(3, 32)
    with torch.no_grad():
        shared = backbone.forward_features(images, prefix)
        explicit = backbone.forward_features(images, prefix.expand(2, -1, -1))
    torch.testing.assert_close(shared, explicit)


def test_gradients_reach_the_prefix_tokens_and_all_parameters():
    backbone = _small(num_prefix_tokens=3).train()
    prefix = torch.randn(2, 3, 32, requires_grad=True)
    backbone.forward_features(torch.randn(2, 3, 64, 64), prefix).square().mean().backward()
    assert prefix.grad is not None and (prefix.grad.abs().sum(-1) > 0).all()
    for name, param in backbone.named_parameters():
        assert param.grad is not None and param.grad.abs().sum() > 0, name


def test_abs_pos_embeds_patch_positions_and_is_trained():
    plain, embedded = _small(num_prefix_tokens=1), _small(num_prefix_tokens=1, abs_pos=True)
    assert plain.pos_embed is None
    assert embedded.pos_embed.shape == (1, 16 * 16, embedded.embed_dim)  # 64 px / stride 4, patches only
    assert n_params(embedded) - n_params(plain) == 16 * 16 * embedded.embed_dim
    images, prefix = torch.randn(2, 3, 64, 64), torch.randn(1, 32)
    before = embedded.forward_features(images, prefix)
    with torch.no_grad():
        embedded.pos_embed[0, 5] += 1.0  # one patch position only
    after = embedded.forward_features(images, prefix)
    assert not torch.allclose(before[:, 0], after[:, 0])  # reaches the prefix token
    embedded.train().forward_features(images, prefix).square().mean().backward()
    assert embedded.pos_embed.grad.abs().sum() > 0


def test_grad_checkpointing_gives_the_same_gradients():
    grads = []
    for enable in (False, True):
        backbone = _small(num_prefix_tokens=1).train()
        backbone.set_grad_checkpointing(enable)
        torch.manual_seed(5)
        images, prefix = torch.randn(2, 3, 64, 64), torch.randn(1, 32)
        backbone.forward_features(images, prefix).sum().backward()
        grads.append(torch.cat([p.grad.flatten() for p in backbone.parameters()]))
    torch.testing.assert_close(grads[0], grads[1])


def test_cpu_micro_batching_gives_the_same_result_and_gradients():
    backbone = _small(num_prefix_tokens=2, scca="conv-qkv").train()
    images, prefix = torch.randn(5, 3, 64, 64), torch.randn(2, 32)
    results = []
    for budget in (0, 300):  # 300 tokens: the 16x16 stage-0 map runs one sample at a time
        backbone.set_cpu_token_budget(budget)
        backbone.zero_grad()
        out = backbone(images, prefix)
        (out * torch.linspace(-1, 1, out.shape[-1])).sum().backward()
        results.append((out.detach(), torch.cat([p.grad.flatten() for p in backbone.parameters()])))
    torch.testing.assert_close(results[0][0], results[1][0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(results[0][1], results[1][1], atol=1e-4, rtol=1e-4)


# ---------------------------------------------------------------- dtypes and torch.compile


def _relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a.float() - b.float()).norm() / b.float().norm()).item()


def test_bf16_cast_and_autocast_agree_with_fp32():
    backbone = _small(num_prefix_tokens=2)
    images, prefix = torch.randn(2, 3, 64, 64), torch.randn(2, 2, 32)
    with torch.no_grad():
        ref = backbone.forward_features(images, prefix)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            auto = backbone.forward_features(images, prefix)
        cast = backbone.to(torch.bfloat16).forward_features(images.bfloat16(), prefix)  # fp32 prefix is cast
    assert cast.dtype == torch.bfloat16 and torch.isfinite(cast).all() and torch.isfinite(auto).all()
    assert _relative_error(auto, ref) < 0.05
    assert _relative_error(cast, ref) < 0.05


def test_bf16_backward_runs():
    backbone = _small(num_prefix_tokens=1, scca="attn-q").train()
    prefix = torch.randn(2, 1, 32, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = backbone.forward_features(torch.randn(2, 3, 64, 64), prefix)
    out.float().square().mean().backward()
    assert torch.isfinite(prefix.grad).all() and prefix.grad.abs().sum() > 0


def test_torch_compile_traces_without_graph_breaks():
    """fullgraph=True through dynamo + AOT autograd (forward and backward); inductor is in the slow test."""
    torch._dynamo.reset()
    backbone = _small(num_prefix_tokens=2, depths=(1, 1, 1, 1), scca="conv-qkv").train()
    compiled = torch.compile(backbone, backend="aot_eager", fullgraph=True)
    images, prefix = torch.randn(2, 3, 64, 64), torch.randn(2, 2, 32, requires_grad=True)
    out = compiled(images, prefix)
    torch.testing.assert_close(out, backbone(images, prefix), atol=1e-5, rtol=1e-5)
    out.sum().backward()
    assert prefix.grad is not None and prefix.grad.abs().sum() > 0


@pytest.mark.slow
def test_torch_compile_inductor_matches_eager():
    torch._dynamo.reset()
    backbone = _small(num_prefix_tokens=1, depths=(1,), embed_dim=16)
    compiled = torch.compile(backbone, fullgraph=True)
    images, prefix = torch.randn(2, 3, 64, 64), torch.randn(1, 16)
    with torch.no_grad():
        torch.testing.assert_close(compiled(images, prefix), backbone(images, prefix), atol=1e-4, rtol=1e-4)


# ---------------------------------------------------------------- checkpoints


def fb_mvit_state_dict(
    depth: int, embed_dim: int, num_heads: int, stage_starts: tuple[int, ...], dim_mul_in_att: bool,
    img_size: int, cls_embed: bool, num_classes: int = 10,
) -> dict[str, torch.Tensor]:
    """Random weights under the facebookresearch/mvit key names and shapes.

    Written from that repository's mvit/models/mvit_model.py (MViT.__init__: flat ``blocks``,
    DIM_MUL / HEAD_MUL = 2 at the stage-start blocks, DIM_MUL_IN_ATT, POOL_KV_STRIDE_ADAPTIVE
    [4, 4], POOL_Q_STRIDE 2 at stage starts, cls_token, norm, head.projection) and
    mvit/models/attention.py (MultiScaleBlock: norm1, attn, norm2, mlp.fc1/fc2, ``proj`` when
    dim != dim_out; MultiScaleAttention: qkv, proj, pool_q/k/v and norm_q/k/v over head_dim,
    rel_pos_h/w of length 2 * max(q_size, kv_size) - 1), with the configs of configs/MVITv2_*.yaml.
    """
    g = torch.Generator().manual_seed(7)

    def rand(*shape):
        return torch.randn(*shape, generator=g) * 0.05

    sd = {"patch_embed.proj.weight": rand(embed_dim, 3, 7, 7), "patch_embed.proj.bias": rand(embed_dim)}
    if cls_embed:
        sd["cls_token"] = rand(1, 1, embed_dim)
    dim_mul = [2.0 if i in stage_starts else 1.0 for i in range(depth + 1)]
    size, kv_stride, dim, heads = img_size // 4, 4, embed_dim, num_heads
    for i in range(depth):
        heads = int(heads * dim_mul[i])
        dim_out = int(dim * dim_mul[i]) if dim_mul_in_att else int(dim * dim_mul[i + 1])
        att_dim = dim_out if dim_mul_in_att else dim
        hd = att_dim // heads
        q_stride = 2 if i in stage_starts else 1
        kv_stride = max(kv_stride // q_stride, 1)
        p = f"blocks.{i}."
        sd |= {p + "norm1.weight": 1 + rand(dim), p + "norm1.bias": rand(dim)}
        sd |= {p + "attn.qkv.weight": rand(3 * att_dim, dim), p + "attn.qkv.bias": rand(3 * att_dim)}
        sd |= {p + "attn.proj.weight": rand(att_dim, att_dim), p + "attn.proj.bias": rand(att_dim)}
        for t in "qkv":
            sd[p + f"attn.pool_{t}.weight"] = 0.3 * rand(hd, 1, 3, 3) / 0.05
            sd |= {p + f"attn.norm_{t}.weight": 1 + rand(hd), p + f"attn.norm_{t}.bias": rand(hd)}
        table = 2 * max(size // q_stride, size // kv_stride) - 1
        sd |= {p + "attn.rel_pos_h": rand(table, hd), p + "attn.rel_pos_w": rand(table, hd)}
        sd |= {p + "norm2.weight": 1 + rand(att_dim), p + "norm2.bias": rand(att_dim)}
        sd |= {p + "mlp.fc1.weight": rand(4 * att_dim, att_dim), p + "mlp.fc1.bias": rand(4 * att_dim)}
        sd |= {p + "mlp.fc2.weight": rand(dim_out, 4 * att_dim), p + "mlp.fc2.bias": rand(dim_out)}
        if dim != dim_out:
            sd |= {p + "proj.weight": rand(dim_out, dim), p + "proj.bias": rand(dim_out)}
        size //= q_stride
        dim = dim_out
    sd |= {"norm.weight": 1 + rand(dim), "norm.bias": rand(dim)}
    sd |= {"head.projection.weight": rand(num_classes, dim), "head.projection.bias": rand(num_classes)}
    return sd


@pytest.mark.parametrize(
    ("depths", "expand_attn", "cls_embed"),
    [((1, 2, 1, 1), True, False), ((2, 1, 2, 1), False, True)],  # S/B-style and L-style blocks
)
def test_facebook_layout_loads_and_matches_timm(depths, expand_attn, cls_embed):
    embed, heads, img = 32, 1, 64
    starts = tuple(sum(depths[:i]) for i in range(1, len(depths)))
    fb = fb_mvit_state_dict(sum(depths), embed, heads, starts, expand_attn, img, cls_embed)
    ref = MultiScaleVit(
        MultiScaleVitCfg(depths=depths, embed_dim=embed, num_heads=heads, expand_attn=expand_attn,
                         use_cls_token=cls_embed),
        img_size=img, num_classes=10,
    ).eval()
    ref.load_state_dict(checkpoint_filter_fn({"model_state": dict(fb)}, ref), strict=True)  # timm's converter
    ours = build_backbone("s", depths=depths, embed_dim=embed, num_heads=heads, expand_attn=expand_attn,
                          img_size=img, num_prefix_tokens=int(cls_embed)).eval()
    report = load_pretrained(ours, fb)
    assert report.missing_scca == [] and "head.fc.weight" in report.dropped
    assert (report.cls_token is not None) == cls_embed
    images = torch.randn(2, 3, img, img)
    with torch.no_grad():
        expected = ref.forward_features(images)
        got = ours.forward_features(images, report.cls_token[0] if cls_embed else None)
    assert (got - expected).abs().max().item() <= 1e-4
    # The mapping alone also gives exactly timm's keys (including head.fc and cls_token).
    mapped = fb_to_timm_keys(fb, depths, expand_attn)
    assert set(mapped) == set(ref.state_dict())


def test_checkpoint_files_safetensors_and_weights_only_pickle(tmp_path):
    from safetensors.torch import save_file

    ref = timm.create_model("mvitv2_tiny", img_size=64).eval()
    sd = {k: v.contiguous() for k, v in ref.state_dict().items()}
    save_file(sd, tmp_path / "t.safetensors")
    torch.save({"model_state": sd, "epoch": 3, "cfg": "MVIT: ..."}, tmp_path / "t.pyth")
    images = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        expected = ref.forward_features(images)
    for name in ("t.safetensors", "t.pyth"):
        ours = build_backbone("t", img_size=64).eval()
        load_pretrained(ours, tmp_path / name)
        with torch.no_grad():
            assert (ours.forward_features(images) - expected).abs().max().item() <= 1e-4


class _Payload:
    def __reduce__(self):
        return (Path.touch, (Path("/tmp/pvit6d-unpickled-marker"),))


def test_pickled_code_is_never_executed(tmp_path):
    marker = Path("/tmp/pvit6d-unpickled-marker")
    marker.unlink(missing_ok=True)
    path = tmp_path / "evil.pth"
    path.write_bytes(pickle.dumps({"model_state": {"w": _Payload()}}))
    with pytest.raises(CheckpointFormatError, match="weights_only"):
        read_state_dict(path)
    assert not marker.exists()
    with pytest.raises(CheckpointNotFoundError, match=r"missing\.safetensors"):
        read_state_dict(tmp_path / "missing.safetensors")
    (tmp_path / "w.npz").write_bytes(b"")
    with pytest.raises(CheckpointFormatError, match="unknown checkpoint suffix"):
        read_state_dict(tmp_path / "w.npz")


def test_rel_pos_tables_resize_to_another_input_size():
    ref = timm.create_model("mvitv2_tiny", img_size=128)
    ours = build_backbone("t", img_size=64)
    report = load_pretrained(ours, ref.state_dict())
    assert report.resized and all("rel_pos" in k for k in report.resized)
    with pytest.raises(CheckpointFormatError, match="missing keys"):
        load_pretrained(build_backbone("s", img_size=64), ref.state_dict())


def test_bench_measures_bf16_only_where_the_device_has_bf16_units(monkeypatch):
    from bench import model as bench_model

    cpu = torch.device("cpu")
    for native, expected in ((False, ["fp32"]), (True, ["fp32", "bf16"])):
        monkeypatch.setattr(bench_model, "supports_bf16", lambda device, native=native: native)
        assert bench_model.resolve_precisions(["auto"], cpu) == expected
        assert bench_model.resolve_precisions(["bf16"], cpu) == ["bf16"]  # asked for, measured anyway
    with pytest.raises(SystemExit):
        bench_model.parse_args(["--precisions", "fp16"])


def test_bench_quick_runs_and_writes_its_section(tmp_path):
    md = tmp_path / "BENCHMARKS.md"
    md.write_text("# Benchmarks\n\n<!-- model-bench:begin -->\nold\n<!-- model-bench:end -->\n\nnotes\n")
    result = subprocess.run(
        [sys.executable, str(REPO / "bench" / "model.py"), "--quick", "--precisions", "fp32,bf16", "--write-md",
         str(md)],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "ratio" in result.stdout and "RoIs/s" in result.stdout
    text = md.read_text()
    assert "old" not in text and text.endswith("notes\n")
    assert "| 1 | fp32 |" in text and "| 1 | bf16 |" in text and "| xxs | 128 | fp32 |" in text
