"""The PHR-VLA policy: SmolVLA's loss untouched, the alignment loss exact, the export a plain SmolVLA."""

from __future__ import annotations

import json

import pytest
import torch
from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
from safetensors import safe_open

from phrvla import tiny
from phrvla.policy import PHRVLAConfig, PHRVLAPolicy
from phrvla.policy.export import export_smolvla
from phrvla.policy.future_head import FutureHead, default_head_width, masked_mse
from phrvla.policy.modeling_phrvla import TARGET, TARGET_MASK

B, CHUNK, H, P, D = 3, 10, 4, 6, 8


def _phr(vlm_dir, **overrides) -> PHRVLAConfig:
    kw = tiny.smolvla_kwargs(vlm_dir, chunk_size=CHUNK)
    kw.update(target_horizon=H, target_num_patches=P, target_dim=D, head_width=16, head_num_heads=2)
    kw.update(overrides)
    return PHRVLAConfig(**kw)


def _batch(seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[0, 2:] = False  # sample 0's episode ends after 2 supervised steps
    target = torch.randn(B, H, P, D, generator=g)
    target[0, 2:] = float("nan")  # past the episode end the store holds NaN: it must not leak
    return {
        "observation.images.wrist": torch.rand(B, 3, 64, 64, generator=g),
        "observation.state": torch.rand(B, 4, generator=g),
        "action": torch.rand(B, CHUNK, 4, generator=g),
        "observation.language.tokens": torch.randint(0, 20, (B, 6), generator=g),
        "observation.language.attention_mask": torch.ones(B, 6, dtype=torch.bool),
        TARGET: target,
        TARGET_MASK: mask,
    }


def _train(policy, steps: int) -> list[tuple[float, float]]:
    torch.manual_seed(123)  # the flow-matching noise and time
    opt = policy.config.get_optimizer_preset().build(policy.parameters())
    out = []
    for step in range(steps):
        loss, info = policy.forward(_batch(step))
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.optimizer_grad_clip_norm)
        opt.step()
        out.append((loss.item(), info["loss_vla"] if "loss_vla" in info else info["loss"]))
    return out


def test_lambda_zero_trains_exactly_like_plain_smolvla(vlm_dir):
    torch.manual_seed(0)
    plain = SmolVLAPolicy(SmolVLAConfig(**tiny.smolvla_kwargs(vlm_dir, chunk_size=CHUNK)))
    torch.manual_seed(0)
    phr = PHRVLAPolicy(_phr(vlm_dir, lambda_align=0.0))
    assert phr.future_head is None
    a, b = _train(plain, 3), _train(phr, 3)
    assert a == b  # bit-identical losses, step after step
    assert len({x for x, _ in a}) == 3  # and training did change them


def test_head_does_not_change_smolvla_or_its_loss(vlm_dir):
    torch.manual_seed(0)
    plain = SmolVLAPolicy(SmolVLAConfig(**tiny.smolvla_kwargs(vlm_dir, chunk_size=CHUNK)))
    torch.manual_seed(0)
    phr = PHRVLAPolicy(_phr(vlm_dir))
    shared = {k: v for k, v in phr.state_dict().items() if not k.startswith("future_head.")}
    assert all(torch.equal(v, plain.state_dict()[k]) for k, v in shared.items())
    batch = _batch(0)
    noise, time = torch.randn(B, CHUNK, 8), torch.full((B,), 0.3)
    loss_plain, _ = plain.forward(dict(batch), noise=noise, time=time)
    loss, info = phr.forward(dict(batch), noise=noise, time=time)
    assert info["loss_vla"] == loss_plain.item()
    seen = []  # an independent capture of what action_out_proj receives
    handle = phr.model.action_out_proj.register_forward_hook(lambda _m, args, _out: seen.append(args[0]))
    z = phr._vla_forward(dict(batch), noise, time)[2]
    handle.remove()
    assert len(seen) == 1 and z is seen[0]
    assert z.shape == (B, CHUNK, phr.model.vlm_with_expert.expert_hidden_size)  # z_t: (B, chunk, expert width)
    pred = phr.predict_future(dict(batch), noise=noise, time=time)  # (B, H, N, D)
    assert pred.shape == (B, H, P, D)
    # independent reference: squared error of the valid (b, h) steps, averaged
    errs = [
        ((pred[b, h] - batch[TARGET][b, h]) ** 2).mean() for b in range(B) for h in range(H) if batch[TARGET_MASK][b, h]
    ]
    align = torch.stack(errs).mean()
    assert info["loss_align"] == pytest.approx(align.item(), rel=1e-6)
    assert loss.item() == pytest.approx(loss_plain.item() + 0.02 * align.item(), rel=1e-6)
    loss.backward()
    grads = [p.grad for p in phr.future_head.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)  # NaN targets past the end don't leak
    assert any(g.abs().sum() > 0 for g in grads)


def test_masked_mse_against_a_hand_computed_value():
    pred = torch.tensor([[[[1.0, 2.0]], [[0.0, 0.0]]], [[[3.0, 3.0]], [[1.0, -1.0]]]])  # (B=2, H=2, N=1, D=2)
    target = torch.tensor([[[[0.0, 0.0]], [[9.0, 9.0]]], [[[1.0, 1.0]], [[float("nan"), 0.0]]]])
    mask = torch.tensor([[True, False], [True, False]])
    # valid: (0,0): ((1)^2 + (2)^2)/2 = 2.5 ; (1,0): (4 + 4)/2 = 4.0 -> mean 3.25
    assert masked_mse(pred, target, mask).item() == 3.25
    assert masked_mse(pred, target, torch.zeros(2, 2, dtype=torch.bool)).item() == 0.0


def test_export_is_a_plain_smolvla_with_identical_actions(vlm_dir, tmp_path):
    torch.manual_seed(0)
    phr = PHRVLAPolicy(_phr(vlm_dir))
    _train(phr, 2)
    rng = torch.get_rng_state()
    out = export_smolvla(phr, tmp_path / "pretrained_model")
    assert torch.equal(torch.get_rng_state(), rng)  # the shell's random init leaves the training run's RNG as it was
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["type"] == "smolvla" and not any(k.startswith(("target_", "lambda_", "head_")) for k in cfg)
    with safe_open(out / "model.safetensors", "pt") as f:
        keys = list(f.keys())
    assert keys and not any(k.startswith("future_head") for k in keys)
    loaded = SmolVLAPolicy.from_pretrained(out)
    assert type(loaded) is SmolVLAPolicy
    obs = {k: v for k, v in _batch(7).items() if k not in (TARGET, TARGET_MASK, "action")}
    noise = torch.randn(B, CHUNK, 8)
    phr.eval()
    want = phr.predict_action_chunk(dict(obs), noise=noise)
    got = loaded.predict_action_chunk(dict(obs), noise=noise)
    assert torch.equal(want, got)


def test_config_rejects_a_horizon_longer_than_the_chunk(vlm_dir):
    with pytest.raises(ValueError, match="longer than the action chunk"):
        _phr(vlm_dir, target_horizon=4, target_stride=3)
    with pytest.raises(ValueError, match="target_granularity"):
        _phr(vlm_dir, target_granularity="pixel")
    with pytest.raises(ValueError, match="compile_model compiles SmolVLA's training forward"):
        _phr(vlm_dir, compile_model=True)
    assert _phr(vlm_dir, compile_model=True, lambda_align=0.0).compile_model  # plain SmolVLA: lerobot's option
    mean = _phr(vlm_dir, target_granularity="mean", target_cameras=("a", "b"))
    assert mean.target_tokens == 2 and mean.target_offsets == [1, 2, 3, 4]


def test_future_head_is_a_small_fraction_of_the_real_action_expert():
    # SmolVLA at the paper's size: expert width 720, chunk 50; SigLIP-base targets, 5 steps of 196 patches
    assert default_head_width(720, 4) == 128  # the width SmolVLA's expert gets by default
    head = FutureHead(in_dim=720, horizon=5, num_tokens=196, out_dim=768, width=128, num_heads=4)
    num = sum(p.numel() for p in head.parameters())
    assert num < 0.01 * 100e6  # the trainable expert is about 100M parameters
    assert head(torch.randn(2, 50, 720)).shape == (2, 5, 196, 768)


def _reference_head(head: FutureHead, z: torch.Tensor) -> torch.Tensor:
    """The head written plainly, per sample, with torch's own attention: what FutureHead.forward must equal."""
    w = head.kv_proj.out_features // 2
    q = (head.step_emb + head.token_emb).reshape(-1, w)  # (L, w)
    out = []
    for zb in z:  # (C, E)
        k, v = head.kv_proj(zb).split(w, dim=-1)
        split = lambda t: t.reshape(t.shape[0], head.num_heads, -1).transpose(0, 1)  # noqa: E731  (h, len, w/h)
        a = torch.nn.functional.scaled_dot_product_attention(split(q), split(k), split(v))  # (h, L, w/h)
        x = q + head.attn_out(a.transpose(0, 1).reshape(-1, w))
        x = x + head.mlp(head.norm_mlp(x))
        out.append(head.out(x).reshape(head.horizon, head.num_tokens, -1))
    return torch.stack(out)


def test_future_head_equals_plain_per_sample_attention():
    torch.manual_seed(0)
    head = FutureHead(in_dim=12, horizon=3, num_tokens=5, out_dim=7, width=16, num_heads=4)
    with torch.no_grad():  # queries of realistic size (the init's 0.02 would make the attention almost uniform)
        head.step_emb.normal_()
        head.token_emb.normal_()
        head.out.weight.normal_()  # initialised to 0 (the first prediction is "no change"), trained away from it
    z = torch.randn(4, 6, 12)
    pred = head(z)
    assert pred.shape == (4, 3, 5, 7)
    torch.testing.assert_close(pred, _reference_head(head, z), rtol=1e-5, atol=1e-5)
    assert not torch.allclose(pred[0], pred[1])  # each sample's prediction depends on its own action tokens


def test_the_untrained_head_predicts_no_change():
    head = FutureHead(in_dim=12, horizon=3, num_tokens=5, out_dim=7, width=16, num_heads=4)
    assert torch.equal(head(torch.randn(2, 6, 12)), torch.zeros(2, 3, 5, 7))  # R² 0 against zero dynamics


def test_head_width_default_scales_with_the_expert_and_is_saved(vlm_dir, tmp_path):
    cfg = _phr(vlm_dir, head_width=None, head_num_heads=4)
    policy = PHRVLAPolicy(cfg)
    expert = policy.model.vlm_with_expert.expert_hidden_size
    assert policy.config.head_width == default_head_width(expert, 4) == policy.future_head.kv_proj.out_features // 2
    assert policy.config.head_width < expert  # a fraction of the tiny expert too (was 128 > 48 before)
    policy.save_pretrained(tmp_path / "p")
    assert json.loads((tmp_path / "p" / "config.json").read_text())["head_width"] == policy.config.head_width
