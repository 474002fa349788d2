"""GridEncoder: output shapes, encodings, input checks."""

import pytest
import torch

from psp.models.encoder import GridEncoder, mlp


def _obs(*batch, shape=(32, 32, 16), seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 3, (*batch, *shape), generator=g, dtype=torch.uint8)


@pytest.mark.parametrize("encoding", ["onehot", "embedding", "value"])
def test_output_shape_any_leading_batch(encoding):
    enc = GridEncoder((32, 32, 16), channels=[16, 32], kernel_sizes=[4, 2], strides=[4, 2], paddings=0,
                      feature_dim=64, encoding=encoding)
    # 32x32x16 -> k4 s4 -> 8x8x4 -> k2 s2 -> 4x4x2 with 32 channels = 1024 conv outputs
    assert enc.conv_out_shape == (32, 4, 4, 2)
    assert enc(_obs(3)).shape == (3, 64)
    assert enc(_obs(2, 5)).shape == (2, 5, 64)


def test_paper_preset_shape():
    enc = GridEncoder((100, 100, 20), channels=[32, 64, 64, 64], kernel_sizes=[4, 3, 3, 3], strides=2,
                      paddings=1, feature_dim=512, encoding="onehot")
    # 100 -> 50 -> 25 -> 13 -> 7 and 20 -> 10 -> 5 -> 3 -> 2: floor((n + 2p - k) / s) + 1
    assert enc.conv_out_shape == (64, 7, 7, 2)
    assert enc(_obs(2, shape=(100, 100, 20))).shape == (2, 512)


def test_onehot_channels_are_indicator_of_drill_and_surface():
    enc = GridEncoder((4, 4, 4), channels=[2], kernel_sizes=[4], strides=[4], paddings=[0], encoding="onehot")
    obs = torch.zeros(1, 4, 4, 4, dtype=torch.uint8)
    obs[0, 0, 0, 0] = 1
    obs[0, 1, 2, 3] = 2
    ch = enc.channels_of(obs)
    assert ch.shape == (1, 2, 4, 4, 4)
    assert ch[0, 0].sum() == 1 and ch[0, 0, 0, 0, 0] == 1  # drill channel
    assert ch[0, 1].sum() == 1 and ch[0, 1, 1, 2, 3] == 1  # surface channel


def test_value_encoding_is_the_cell_value():
    enc = GridEncoder((4, 4, 4), channels=[2], kernel_sizes=[4], strides=[4], paddings=[0], encoding="value")
    obs = _obs(2, shape=(4, 4, 4))
    assert torch.equal(enc.channels_of(obs)[:, 0], obs.float())


def test_wrong_grid_and_bad_arguments_fail_clearly():
    enc = GridEncoder((32, 32, 16), channels=[8], kernel_sizes=[4], strides=[4], paddings=[0])
    with pytest.raises(ValueError, match="does not match the encoder's grid_shape"):
        enc(_obs(1, shape=(16, 16, 16)))
    with pytest.raises(ValueError, match="kernel_sizes has 1 entries but there are 2 conv layers"):
        GridEncoder((32, 32, 16), channels=[8, 8], kernel_sizes=[4])
    with pytest.raises(ValueError, match="encoding must be one of"):
        GridEncoder((32, 32, 16), encoding="bits")
    with pytest.raises(ValueError, match="reduces grid"):
        GridEncoder((4, 4, 4), channels=[8, 8], kernel_sizes=[4, 4], strides=[4, 4], paddings=[0, 0])
    with pytest.raises(ValueError, match="unknown activation"):
        GridEncoder((32, 32, 16), activation="gelu2")


def test_mlp_last_layer_gain():
    torch.manual_seed(0)
    net = mlp(8, [16], 11, "elu", out_std=0.01)
    last = net[-1]
    assert last.weight.shape == (11, 16)
    assert torch.all(last.bias == 0)
    # orthogonal init with gain g: rows are orthogonal with norm g (11 <= 16 rows)
    gram = last.weight @ last.weight.T
    assert torch.allclose(gram, 0.01**2 * torch.eye(11), atol=1e-7)


def _assert_patch_path_matches_conv(enc, obs):
    """Features and parameter gradients of the patch path equal Conv3d's on ``obs``."""
    outs, grads = [], []
    for patch in (False, True):
        enc.patchify = patch
        enc.zero_grad()
        y = enc(obs)
        (y * torch.linspace(-1, 1, y.shape[-1])).sum().backward()
        outs.append(y.detach())
        grads.append([p.grad.clone() for p in enc.parameters()])
    enc.patchify = True
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-5, atol=1e-6)
    for g1, g0 in zip(grads[1], grads[0], strict=True):
        torch.testing.assert_close(g1, g0, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("encoding", ["value", "onehot", "embedding", "counts"])
def test_patch_path_is_the_conv_stack(encoding):
    """kernel = stride, no padding: the patch-matmul path gives Conv3d's features and gradients
    (grid 18 x 16 x 9 is not a multiple of the patches: the remainder is dropped, as Conv3d does)."""
    torch.manual_seed(0)
    enc = GridEncoder((18, 16, 9), channels=(4, 6), kernel_sizes=(4, 2), strides=(4, 2), paddings=0,
                      encoding=encoding)
    assert enc.patchify
    obs = torch.randint(0, 6 if encoding == "counts" else 3, (5, 18, 16, 9), dtype=torch.uint8)
    _assert_patch_path_matches_conv(enc, obs)
    # overlapping kernels keep Conv3d
    assert not GridEncoder((16, 16, 8), channels=(4,), kernel_sizes=3, strides=2, paddings=1).patchify


@pytest.mark.parametrize("encoding", ["value", "onehot"])
@pytest.mark.parametrize("shape", [(32, 32, 16), (18, 16, 9)])
def test_sparse_first_layer_is_the_conv_stack(encoding, shape):
    """A grid with few occupied cells (as the drill-frame observation: ~1 in 8 patches holds one)
    takes the sparse layer-1 path: features and gradients still equal Conv3d's, and empty patches
    give exactly act(b)."""
    torch.manual_seed(1)
    enc = GridEncoder(shape, channels=(4, 6), kernel_sizes=(4, 2), strides=(4, 2), paddings=0, encoding=encoding)
    g = torch.Generator().manual_seed(2)
    obs = torch.randint(1, 3, (6, *shape), generator=g, dtype=torch.uint8)
    obs *= torch.rand(obs.shape, generator=g) < 0.004  # ~0.4 % of cells: most 4^3 patches empty
    cut = obs[:, : shape[0] // 8 * 8, : shape[1] // 8 * 8, : shape[2] // 8 * 8]
    full = cut.reshape(6, cut.shape[1] // 4, 4, cut.shape[2] // 4, 4, -1, 4).amax((2, 4, 6)) > 0
    assert 0 < full.float().mean() < 0.5  # below half the patches: the sparse branch runs
    _assert_patch_path_matches_conv(enc, obs)
    # the all-empty grid: every layer-1 output is act(b1), so the features are a constant row
    empty = enc(torch.zeros(2, *shape, dtype=torch.uint8))
    assert torch.equal(empty[0], empty[1])


def test_counts_encoding_by_hand():
    """Cells 0 (empty), 1 (drill), 2 (one point), 5 (four points): channels drill = (0, 1, 0, 0),
    points = (0, 0, 1, 4); on a binary grid (0, 1, 2) the same as "onehot"."""
    enc = GridEncoder((4, 1, 1), channels=(2,), kernel_sizes=1, strides=1, paddings=0, encoding="counts")
    obs = torch.tensor([0, 1, 2, 5], dtype=torch.uint8).view(1, 4, 1, 1)
    ch = enc.channels_of(obs)
    assert ch[0, :, :, 0, 0].tolist() == [[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 4.0]]
    onehot = GridEncoder((4, 1, 1), channels=(2,), kernel_sizes=1, strides=1, paddings=0, encoding="onehot")
    binary = obs.clamp(max=2)
    assert torch.equal(enc.channels_of(binary), onehot.channels_of(binary))
