import sys

import numpy as np
import pytest
import torch

from g3t import G3T, plot_gate_map

PNG = b"\x89PNG\r\n\x1a\n"


def test_gate_map_png_beside_the_image(tmp_path):
    torch.manual_seed(0)
    out = G3T(12, 8, 16, num_heads=2)(torch.randn(2, 4, 12), torch.randn(2, 2, 16, 8))
    image = torch.rand(3, 32, 32)
    fig = plot_gate_map(out.gate, image, sample=1, path=tmp_path / "gate.png", title="gate")
    assert (tmp_path / "gate.png").read_bytes()[:8] == PNG
    assert len(fig.axes) == 4  # image, heat map, overlay, colour bar
    heat = fig.axes[1].images[0].get_array()
    expected = out.gate[1, :, 0].detach().reshape(4, 4).numpy()
    np.testing.assert_allclose(np.asarray(heat), expected, rtol=1e-6)


def test_gate_map_alone_and_on_a_rectangular_grid(tmp_path):
    gate = torch.rand(6, 3).softmax(-1)
    fig = plot_gate_map(gate, view=2, grid=(2, 3), path=tmp_path / "g.png")
    assert (tmp_path / "g.png").read_bytes()[:8] == PNG
    assert np.asarray(fig.axes[0].images[0].get_array()).shape == (2, 3)
    with pytest.raises(ValueError, match=r"gate has 6 tokens.*pass grid=\(h, w\)"):
        plot_gate_map(gate)
    with pytest.raises(ValueError, match=r"view must be in \[0, 3\)"):
        plot_gate_map(gate, view=3, grid=(2, 3))
    with pytest.raises(ValueError, match=r"gate must be \[B, M, V\] or \[M, V\]"):
        plot_gate_map(torch.rand(6), grid=(2, 3))


def test_missing_matplotlib_names_the_plot_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(ImportError, match=r"optional 'plot' extra.*aml-g3t\[plot\]"):
        plot_gate_map(torch.rand(4, 2))
