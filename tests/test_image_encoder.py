"""The image encoder runs each agent through its own group of the stacked convolutions: the same function, to
rounding, as one grouped convolution per layer (its parameters and the checkpoint layout unchanged), decentralized."""

import torch

from mango_learn.nets import ImageEncoder


def _encoder_and_images(members: int = 3, batch: int = 5, size: int = 16) -> tuple[ImageEncoder, torch.Tensor]:
    torch.manual_seed(0)
    enc = ImageEncoder(members, size, features=24)
    images = torch.randint(0, 256, (members, batch, size, size, 3), dtype=torch.uint8)
    return enc, images


def test_per_agent_forward_and_gradients_equal_the_grouped_convolution():
    enc, images = _encoder_and_images()
    out = enc(images)
    assert out.shape == (3, 5, 24)
    grads = torch.autograd.grad(out.square().sum(), list(enc.parameters()))
    ref = enc.forward_grouped(images)
    ref_grads = torch.autograd.grad(ref.square().sum(), list(enc.parameters()))
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-6)  # sums over 5 × 16 × 16 positions, summed differently


def test_agent_k_sees_only_its_own_images():
    enc, images = _encoder_and_images()
    other = images.clone()
    other[1] = 255 - other[1]
    a, b = enc(images), enc(other)
    assert torch.equal(a[0], b[0]) and torch.equal(a[2], b[2]) and not torch.allclose(a[1], b[1])


def test_the_parameters_keep_the_grouped_layout_checkpoints_store():
    enc, _ = _encoder_and_images(members=2)
    shapes = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert shapes["convs.0.weight"] == (32, 3, 3, 3) and shapes["convs.0.bias"] == (32,)
    assert shapes["convs.2.conv1.weight"] == (32, 16, 3, 3) and shapes["convs.8.conv2.weight"] == (64, 32, 3, 3)
    residual = ("conv1.weight", "conv1.bias", "conv2.weight", "conv2.bias")
    want = [f"convs.{i}.{p}" for i, names in ((0, ("weight", "bias")), (2, residual), (3, ("weight", "bias")),
                                              (5, residual), (6, ("weight", "bias")), (8, residual)) for p in names]
    assert [k for k in shapes if k.startswith("convs.")] == want  # fmt: skip
