"""Tests of coteach.tasks.flow.conv: the tap-wise weight gradient equals nn.Conv2d's."""
from __future__ import annotations

import pytest
import torch
import torch.nn as nn

from coteach.tasks.flow import conv as conv_mod
from coteach.tasks.flow.conv import Conv2d, tapwise_weight_grad


def pair_of_layers(cin, cout, k, stride=1, dilation=1, bias=True):
    torch.manual_seed(0)
    ref = nn.Conv2d(cin, cout, k, stride=stride, dilation=dilation, padding=dilation * (k - 1) // 2, bias=bias)
    ours = Conv2d(cin, cout, k, stride=stride, dilation=dilation, padding=dilation * (k - 1) // 2, bias=bias)
    ours.load_state_dict(ref.state_dict())
    return ref, ours


def grads(layer, x, g):
    x = x.clone().requires_grad_(True)
    layer.zero_grad()
    y = layer(x)
    y.backward(g)
    return y.detach(), x.grad, layer.weight.grad, None if layer.bias is None else layer.bias.grad


@pytest.mark.parametrize("k,dilation,bias,channels_last", [
    (3, 1, True, True), (3, 2, True, False), (3, 4, False, True), (1, 1, True, True), (5, 1, True, False)])
def test_gradients_equal_nn_conv2d(k, dilation, bias, channels_last):
    ref, ours = pair_of_layers(6, 5, k, dilation=dilation, bias=bias)
    x = torch.randn(3, 6, 11, 17)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last)
    g = torch.randn(3, 5, 11, 17)
    assert ours._tapwise(x)
    for a, b in zip(grads(ref, x, g), grads(ours, x, g)):
        if a is None:
            assert b is None
        else:
            assert torch.allclose(a, b, atol=1e-5, rtol=1e-4), (a - b).abs().max()


def test_the_chunks_cover_every_pixel(monkeypatch):
    # chunks far smaller than the maps: the same gradient as one chunk
    x, g = torch.randn(2, 4, 9, 13), torch.randn(2, 3, 9, 13)
    whole = tapwise_weight_grad(g, x, 3, 2, 2)
    monkeypatch.setattr(conv_mod, "CHUNK_ROWS", 7)
    assert torch.allclose(tapwise_weight_grad(g, x, 3, 2, 2), whole, atol=1e-5)
    ref = torch.ops.aten.convolution_backward(g, x, torch.zeros(3, 4, 3, 3), None, [1, 1], [2, 2], [2, 2],
                                              False, [0, 0], 1, [False, True, False])[1]
    assert torch.allclose(whole, ref, atol=1e-5, rtol=1e-4)


def test_other_layers_and_passes_are_plain_conv2d():
    x = torch.randn(1, 4, 8, 8)
    strided = Conv2d(4, 4, 3, stride=2, padding=1)
    assert not strided._tapwise(x)
    ref, ours = pair_of_layers(4, 4, 3)
    with torch.no_grad():
        assert not ours._tapwise(x)
        assert torch.equal(ours(x), ref(x))
    ours.weight.requires_grad_(False)
    assert not ours._tapwise(x)
    try:
        Conv2d.tapwise_weight_grad = False
        assert not pair_of_layers(4, 4, 3)[1]._tapwise(x)
    finally:
        Conv2d.tapwise_weight_grad = True
