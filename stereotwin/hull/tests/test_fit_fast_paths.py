"""The fit's fast paths equal their plain definitions (issue 12, item 4)."""

import pytest
import torch
import torch.nn.functional as F

from stereotwin.hull.losses import (descriptor_losses, loss_centeredness, loss_circumference,
                                    loss_mean_radius)
from stereotwin.hull.networks import Discriminator, GroupedBatchNorm1d, _periodic_conv
from stereotwin.hull.projection import soft_maximum
from stereotwin.hull.rotations import EulerCoefficientRotator, euler_matrix, CoefficientRotator


@pytest.mark.parametrize("length", [1, 2, 4, 16])
def test_circulant_convolution_equals_circular_conv1d(length):
    torch.manual_seed(length)
    conv = torch.nn.Conv1d(3, 5, kernel_size=3)
    x = torch.randn(7, length, 3)
    padded = F.pad(x.transpose(1, 2), (1, 1), mode="circular")
    ref = F.conv1d(padded, conv.weight, conv.bias).transpose(1, 2)
    assert torch.allclose(_periodic_conv(x, conv), ref, atol=1e-5)


def test_frozen_discriminator_equals_the_layers_and_follows_its_weights():
    torch.manual_seed(0)
    d = Discriminator()
    x = 20 + 3 * torch.randn(64, 16)
    d.train()
    d(x, groups=4)  # running statistics away from their initial values
    d.eval()
    x = x.requires_grad_(True)
    ref = d(x)  # parameters require grad: conv, BatchNorm, ReLU, pools layer by layer
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    d.requires_grad_(False)
    fast = d(x)  # one matrix product per convolution, BatchNorm folded in
    (g_fast,) = torch.autograd.grad(fast.sum(), x)
    assert torch.allclose(fast, ref, atol=1e-5) and torch.allclose(g_fast, g_ref, atol=1e-6)
    with torch.no_grad():
        d.cb8.conv.weight.mul_(1.5)  # an optimiser step: the cached matrices must follow
        d.cb15.bn.running_var.mul_(2.0)
    after = d(x)
    d.requires_grad_(True)
    assert not torch.allclose(after, fast, atol=1e-4)
    assert torch.allclose(after, d(x), atol=1e-5)
    # fused Adam steps in place without a version bump: the fit calls parameters_changed()
    opt = torch.optim.Adam(d.parameters(), lr=0.05, fused=True)
    d(x).sum().backward()
    opt.step()
    d.parameters_changed()
    stepped = d(x.detach())
    d.requires_grad_(False)
    assert torch.allclose(d(x.detach()), stepped, atol=1e-5)


def test_grouped_batchnorm_running_statistics_equal_separate_batches():
    torch.manual_seed(2)
    ours, ref = GroupedBatchNorm1d(4), torch.nn.BatchNorm1d(4)
    x = 3 * torch.randn(5 * 32, 8, 4) + 1
    y = ours(x, groups=5)
    parts = [ref(x[i * 32:(i + 1) * 32].transpose(1, 2)).transpose(1, 2) for i in range(5)]
    assert torch.allclose(y, torch.cat(parts), atol=1e-5)
    assert torch.allclose(ours.running_mean, ref.running_mean, atol=1e-6)
    assert torch.allclose(ours.running_var, ref.running_var, rtol=1e-5)


def test_descriptor_losses_in_one_pass():
    gen = torch.Generator().manual_seed(3)
    s = (15 + 3 * torch.rand(128, 16, generator=gen)).requires_grad_(True)
    m = 14 + 3 * torch.rand(128, 16, generator=gen)
    losses, means = descriptor_losses(s, m)
    ref = torch.stack([f(s, m) for f in (loss_mean_radius, loss_circumference, loss_centeredness)])
    assert torch.allclose(losses, ref, rtol=1e-6)
    (g,) = torch.autograd.grad(losses.sum(), s)
    (g_ref,) = torch.autograd.grad(ref.sum(), s)
    assert torch.allclose(g, g_ref, atol=1e-7)
    assert means[0] == pytest.approx(float(m.mean()), rel=1e-6)


def test_hand_written_gradients():
    v = (3 * torch.randn(4, 6, 8, dtype=torch.float64)).requires_grad_(True)
    for tau in (1.0, 0.3):
        assert torch.autograd.gradcheck(lambda x: soft_maximum(x, temperature=tau), (v,))
        assert torch.autograd.gradcheck(lambda x: soft_maximum(x, dim=1, temperature=tau), (v,))
    rot = EulerCoefficientRotator()
    a = torch.randn(5, 49, dtype=torch.float64, requires_grad=True)
    angles = rot.draw(5, torch.Generator().manual_seed(4))
    assert torch.autograd.gradcheck(lambda c: rot.rotate(c, *angles), (a,))
    exact = CoefficientRotator().rotate(a.detach(), euler_matrix(*angles))
    assert torch.allclose(rot.rotate(a.detach(), *angles), exact, atol=1e-10)
