import torch

from cari4d.geometry.gather import take, take2


def test_take_and_take2_equal_indexing_in_value_and_gradient():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(5, 7, 3, generator=g, requires_grad=True)
    i = torch.randint(0, 5, (4, 6), generator=g)
    j = torch.randint(0, 7, (4, 6), generator=g)
    for fast, ref in ((lambda: take2(x, i, j), lambda: x[i, j]),
                      (lambda: take2(x, i[:, :1], j), lambda: x[i[:, :1], j]),  # broadcast indices
                      (lambda: take(x, i), lambda: x[i])):
        a, b = fast(), ref()
        assert a.shape == b.shape and torch.equal(a, b)
        w = torch.randn(a.shape, generator=g)
        ga, = torch.autograd.grad((a * w).sum(), x)
        gb, = torch.autograd.grad((b * w).sum(), x)
        assert torch.allclose(ga, gb, atol=1e-6) and ga.abs().sum() > 0  # repeated indices accumulate
