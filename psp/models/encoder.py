"""3D-CNN feature extractor for the rasterised drill-frame observation (SPEC section 7).

The observation is a uint8 grid with three cell values: 0 empty, 1 drill, 2 surface point.
The encoder turns the cell values into channels (one-hot of the two non-empty values, or a
learned embedding of all three), runs a Conv3d stack and one fully connected layer.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

NUM_CELL_VALUES = 3  # 0 empty, 1 drill, 2 surface point
ENCODINGS = ("onehot", "embedding", "value")

_ACTIVATIONS: dict[str, type[nn.Module]] = {
    "relu": nn.ReLU,
    "elu": nn.ELU,
    "tanh": nn.Tanh,
    "silu": nn.SiLU,
}


def activation_class(name: str) -> type[nn.Module]:
    """``nn.Module`` class for an activation name ("relu", "elu", "tanh", "silu")."""
    try:
        return _ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {sorted(_ACTIVATIONS)}") from None


def _per_layer(value: int | Sequence[int], n: int, name: str) -> list[int]:
    """Broadcast one int to ``n`` layers, or check a per-layer list has length ``n``."""
    if isinstance(value, int):
        return [value] * n
    values = [int(v) for v in value]
    if len(values) != n:
        raise ValueError(f"{name} has {len(values)} entries but there are {n} conv layers (channels)")
    return values


class GridEncoder(nn.Module):
    """uint8[*B, X, Y, Z] observation -> float32[*B, feature_dim] features.

    Args:
        grid_shape: (X, Y, Z) cells of the observation (taken from the env's spec).
        channels: output channels of each Conv3d layer.
        kernel_sizes: one kernel edge for all layers, or one per layer.
        strides: one stride for all layers, or one per layer.
        paddings: one padding for all layers, or one per layer.
        feature_dim: width of the fully connected layer after the conv stack.
        encoding: how cell values become input channels: "onehot" (2 channels: cell == 1,
            cell == 2; empty cells are zero), "embedding" (a learned ``embedding_dim`` vector
            per cell value) or "value" (1 channel: the cell value itself, drill = 1, surface
            point = 2; the cheapest on CPU, where the float conversion of the grid dominates).
        embedding_dim: channels of the "embedding" encoding.
        activation: activation after every layer ("relu", "elu", "tanh", "silu").
    """

    def __init__(
        self,
        grid_shape: Sequence[int],
        channels: Sequence[int] = (16, 32, 32),
        kernel_sizes: int | Sequence[int] = 3,
        strides: int | Sequence[int] = 2,
        paddings: int | Sequence[int] = 1,
        feature_dim: int = 128,
        encoding: str = "onehot",
        embedding_dim: int = 4,
        activation: str = "elu",
    ):
        super().__init__()
        self.grid_shape = tuple(int(s) for s in grid_shape)
        if len(self.grid_shape) != 3 or min(self.grid_shape) < 1:
            raise ValueError(f"grid_shape must be three positive cell counts (X, Y, Z), got {grid_shape}")
        if len(channels) == 0:
            raise ValueError("channels must list at least one Conv3d layer")
        n = len(channels)
        kernels = _per_layer(kernel_sizes, n, "kernel_sizes")
        strides_ = _per_layer(strides, n, "strides")
        paddings_ = _per_layer(paddings, n, "paddings")
        act = activation_class(activation)
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
        self.encoding = encoding
        self.embedding = nn.Embedding(NUM_CELL_VALUES, embedding_dim) if encoding == "embedding" else None
        in_channels = self._in_channels()
        layers: list[nn.Module] = []
        for c, k, s, p in zip(channels, kernels, strides_, paddings_, strict=True):
            layers += [nn.Conv3d(in_channels, int(c), kernel_size=k, stride=s, padding=p), act()]
            in_channels = int(c)
        self.conv = nn.Sequential(*layers)
        size = list(self.grid_shape)
        for k, s, p in zip(kernels, strides_, paddings_, strict=True):
            size = [(n + 2 * p - k) // s + 1 for n in size]  # Conv3d output size per axis
            if min(size) < 1:
                raise ValueError(
                    f"the conv stack reduces grid {self.grid_shape} to nothing; use fewer layers, "
                    "smaller strides or more padding"
                )
        with torch.no_grad():
            conv_out = self.conv(torch.zeros(1, self._in_channels(), *self.grid_shape))
        self.conv_out_shape = tuple(conv_out.shape[1:])
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(conv_out.numel(), feature_dim), act())
        self.feature_dim = int(feature_dim)
        #: run the conv stack as patch matmuls (``_patch_forward``) when every layer's kernel equals its
        #: stride with no padding: the same function of the same parameters, several times faster on
        #: CPU than Conv3d (whose backward dominated a PPO update). Tests set it False to compare.
        self.patchify = all(k == s and p == 0 for k, s, p in zip(kernels, strides_, paddings_, strict=True))

    def _in_channels(self) -> int:
        if self.encoding == "onehot":
            return NUM_CELL_VALUES - 1
        if self.encoding == "value":
            return 1
        return self.embedding.embedding_dim

    def channels_of(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8[B, X, Y, Z] -> float32[B, C, X, Y, Z] input channels."""
        if self.encoding == "value":
            return obs.unsqueeze(1).float()
        if self.encoding == "onehot":
            # one-hot without the "empty" channel: empty cells carry no signal
            values = torch.arange(1, NUM_CELL_VALUES, device=obs.device, dtype=obs.dtype)
            return (obs.unsqueeze(1) == values.view(1, -1, 1, 1, 1)).float()
        return self.embedding(obs.long()).permute(0, 4, 1, 2, 3)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8[*B, X, Y, Z] -> float32[*B, feature_dim]."""
        if tuple(obs.shape[-3:]) != self.grid_shape:
            raise ValueError(
                f"observation grid {tuple(obs.shape[-3:])} does not match the encoder's "
                f"grid_shape {self.grid_shape}; build the model from the env's observation spec"
            )
        batch = obs.shape[:-3]
        obs = obs.reshape(-1, *self.grid_shape)
        if self.patchify and torch.is_grad_enabled():
            x = self._patch_forward(obs)
        else:  # without autograd Conv3d's forward is the faster one (no backward to pay for)
            x = self.conv(self.channels_of(obs))
        return self.fc(x).reshape(*batch, self.feature_dim)

    def _patch_forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The conv stack for kernel = stride, padding 0, as one matmul per layer (uint8[B, X, Y, Z] in).

        Such a Conv3d tiles the grid into disjoint k^3 patches (cells beyond the last whole patch
        are dropped, as Conv3d does) and applies the same affine map to each: with the patch's
        values flattened in the weight's (in_channel, kx, ky, kz) order, out = W.view(out, -1) @
        patch + b. Runs channels-last, [B, X, Y, Z, C], and returns Conv3d's layout
        float[B, C, X', Y', Z'] so ``fc`` is unchanged. Its backward is a matmul, where Conv3d's
        CPU backward cost about 4x its forward. The "value" encoding shuffles the uint8 grid
        before the float conversion (a quarter of the bytes to move).
        """
        if self.encoding == "value":
            x = obs.unsqueeze(-1)
        else:
            x = self.channels_of(obs).permute(0, 2, 3, 4, 1)
        mods = list(self.conv)
        for conv, act in zip(mods[::2], mods[1::2], strict=True):
            kx, ky, kz = conv.kernel_size
            b, nx, ny, nz, c = x.shape
            mx, my, mz = nx // kx, ny // ky, nz // kz
            x = x[:, : mx * kx, : my * ky, : mz * kz]
            x = x.reshape(b, mx, kx, my, ky, mz, kz, c).permute(0, 1, 3, 5, 7, 2, 4, 6)
            x = x.reshape(b, mx, my, mz, c * kx * ky * kz).to(conv.weight.dtype)
            x = act(nn.functional.linear(x, conv.weight.reshape(conv.out_channels, -1), conv.bias))
        return x.permute(0, 4, 1, 2, 3)


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, activation: str, out_std: float) -> nn.Sequential:
    """Fully connected net; the last layer is orthogonally initialised with gain ``out_std``.

    A small ``out_std`` (0.01 for logits) starts the policy near uniform; 1.0 for values.
    """
    act = activation_class(activation)
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers += [nn.Linear(d, int(h)), act()]
        d = int(h)
    last = nn.Linear(d, out_dim)
    nn.init.orthogonal_(last.weight, gain=out_std)
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)
