import pytest
import torch

from g3t import ConsistencyRefinement
from tests.g3t._helpers import reference_mhsa


def test_matches_the_equation():
    """phi_geo = MHSA([phi' ; z_fused]) + [phi' ; z_fused]."""
    torch.manual_seed(0)
    stage = ConsistencyRefinement(16, num_heads=4)
    phi, z = torch.randn(2, 5, 16), torch.randn(2, 3, 16)
    x = torch.cat([phi, z], dim=1)
    torch.testing.assert_close(stage(phi, z), reference_mhsa(stage.block.attn, x) + x)


def test_masks_remove_keys_and_zero_outputs():
    torch.manual_seed(0)
    stage = ConsistencyRefinement(16, num_heads=2, block=dict(pre_norm=True, ffn=True))
    phi, z = torch.randn(2, 5, 16), torch.randn(2, 3, 16)
    vm = torch.tensor([[True, True, False, True, False], [True] * 5])
    lm = torch.tensor([[True, True, True], [False, False, False]])
    out = stage(phi, z, vggt_mask=vm, latent_mask=lm)
    mask = torch.cat([vm, lm], dim=1)
    assert (out[~mask] == 0).all()
    phi2 = torch.where(vm[..., None], phi, torch.randn_like(phi) * 1e3)
    z2 = torch.where(lm[..., None], z, torch.randn_like(z) * 1e3)
    assert torch.equal(out, stage(phi2, z2, vggt_mask=vm, latent_mask=lm))
    # the second sample's latent tokens are all masked: its VGGT part refines alone
    alone = stage(phi[1:], z[1:, :0])
    torch.testing.assert_close(out[1:, :5], alone, atol=1e-6, rtol=1e-5)


def test_wrong_shapes_name_the_tensor():
    stage = ConsistencyRefinement(16, num_heads=2)
    with pytest.raises(ValueError, match=r"fused_latents must be \[B, M, 16\] with B=2"):
        stage(torch.randn(2, 5, 16), torch.randn(2, 3, 8))
    with pytest.raises(ValueError, match=r"vggt_tokens must be \[B, N, 16\]"):
        stage(torch.randn(2, 5, 8), torch.randn(2, 3, 16))
    with pytest.raises(ValueError, match=r"latent_mask must be \[B, M\] with B=2, M=3"):
        stage(torch.randn(2, 5, 16), torch.randn(2, 3, 16), latent_mask=torch.ones(2, 4) > 0)
