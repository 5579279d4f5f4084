"""A trained head tells the time convention apart: t = 0 is noise, t = 1 is data.

The target is bimodal (every chunk is +c or -c with equal probability, whatever the context).
An a-prediction head trained and sampled under one convention lands on a mode; one whose
training input is built the other way round (``interpolate(noise, actions, t)``) stops short
of the modes, between them.
"""

import torch

from aml import AMLHead

C_MODE, H, D, CTX = 1.0, 2, 2, 4


def _train(steps: int = 300, batch: int = 128) -> AMLHead:
    torch.manual_seed(0)
    head = AMLHead(D, H, CTX, hidden_dim=32, depth=1, num_heads=2, prediction="action")
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    ctx = torch.ones(batch, 1, CTX)
    for _ in range(steps):
        sign = torch.randint(0, 2, (batch, 1, 1), generator=g).float() * 2 - 1
        actions = (C_MODE * sign).expand(batch, H, D)
        loss = head(ctx, actions, generator=g).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    return head.eval()


def test_a_trained_head_samples_land_on_the_modes():
    head = _train()
    n = 512
    sample = head.predict_action(torch.ones(n, 1, CTX), generator=torch.Generator().manual_seed(1))
    dist = (sample.abs() - C_MODE).abs()  # distance of each entry to the nearer mode
    assert dist.mean() < 0.12 * C_MODE, float(dist.mean())
    assert (dist < 0.1 * C_MODE).float().mean() > 0.75
    # both modes are reached, in equal shares (4 standard errors: 0.09)
    frac = (sample.mean(dim=(1, 2)) > 0).float().mean()
    assert 0.41 < frac < 0.59, float(frac)
