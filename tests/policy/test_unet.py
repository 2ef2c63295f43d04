"""The conditional U-Net: shapes at several horizons, horizon checks, FiLM conditioning."""

from __future__ import annotations

import pytest
import torch

from pandora_policy.unet import ConditionalUnet1D, SinusoidalPosEmb

torch.set_num_threads(1)
_TINY = (16, 32, 64)


@pytest.mark.parametrize("horizon", [4, 8, 16, 32])
def test_shapes_at_several_horizons(horizon: int) -> None:
    net = ConditionalUnet1D(45, 20, _TINY, cond_embed_dim=32, step_embed_dim=16)
    x = torch.randn(3, horizon, 45)
    out = net(x, torch.tensor([0, 50, 99]), torch.randn(3, 20))
    assert out.shape == (3, horizon, 45)
    assert torch.isfinite(out).all()


def test_horizon_must_survive_downsampling() -> None:
    net = ConditionalUnet1D(45, 20, _TINY, cond_embed_dim=32, step_embed_dim=16)
    with pytest.raises(ValueError, match="divisible by 4"):
        net(torch.randn(1, 6, 45), torch.tensor([1]), torch.randn(1, 20))


def test_down_dims_must_fit_groupnorm() -> None:
    with pytest.raises(ValueError, match="GroupNorm"):
        ConditionalUnet1D(45, 20, (12, 24))


def test_film_actually_conditions() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(45, 20, _TINY, cond_embed_dim=32, step_embed_dim=16).eval()
    x = torch.randn(1, 16, 45)
    k = torch.tensor([10])
    c1, c2 = torch.randn(1, 20), torch.randn(1, 20)
    with torch.no_grad():
        y1, y1b, y2 = net(x, k, c1), net(x, k, c1), net(x, k, c2)
        y_other_step = net(x, torch.tensor([90]), c1)
    assert torch.equal(y1, y1b)
    assert (y1 - y2).abs().mean() > 1e-3  # different conditioning, different prediction
    assert (y1 - y_other_step).abs().mean() > 1e-3  # the diffusion step conditions too
    # FiLM reaches every block: the conditioning changes each block's scale and bias.
    emb1 = torch.cat([net.step_encoder(k), net.encode_cond(c1)], -1)
    emb2 = torch.cat([net.step_encoder(k), net.encode_cond(c2)], -1)
    for block in net._blocks:
        (s1, b1), (s2, b2) = block.film(emb1), block.film(emb2)
        assert not torch.allclose(s1, s2) and not torch.allclose(b1, b2)


def test_precomputed_film_matches_forward() -> None:
    net = ConditionalUnet1D(45, 20, _TINY, cond_embed_dim=0, step_embed_dim=16).eval()
    x, k, c = torch.randn(2, 8, 45), torch.tensor([3, 7]), torch.randn(2, 20)
    with torch.no_grad():
        film = net.film_params(k, net.encode_cond(c))
        assert torch.allclose(net.denoise(x, film), net(x, k, c))


def test_step_embedding_distinguishes_steps() -> None:
    emb = SinusoidalPosEmb(16)(torch.arange(100))
    assert emb.shape == (100, 16)
    assert torch.cdist(emb, emb).fill_diagonal_(1.0).min() > 1e-3


def test_local_conditioning_reaches_the_output_around_its_own_step() -> None:
    torch.manual_seed(0)
    net = ConditionalUnet1D(45, 20, _TINY, cond_embed_dim=32, step_embed_dim=16,
                            local_dim=7).eval()
    x, k, c = torch.randn(1, 16, 45), torch.tensor([10]), torch.randn(1, 20)
    local = torch.randn(1, 16, 7)
    moved = local.clone()
    moved[0, 12] += 1.0  # one step's local conditioning changes
    with torch.no_grad():
        y, y_moved = net(x, k, c, local), net(x, k, c, moved)
    change = (y_moved - y).abs().mean(-1)[0]
    assert change[12] > 1e-3
    assert int(change.argmax()) in range(10, 15)  # read at (around) its own step
    with pytest.raises(ValueError, match="local conditioning"):
        net(x, k, c)
