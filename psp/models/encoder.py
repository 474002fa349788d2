"""3D-CNN feature extractor for the rasterised drill-frame observation (method section 7).

The observation is a uint8 grid with three cell values: 0 empty, 1 drill, 2 surface point
(a counting view, ``SimConfig.fine_obs_counts``: 1 + the number of points, 2..255). The encoder
turns the cell values into channels (one-hot of the two non-empty values, a learned embedding of
all three, the value itself, or drill and point count), runs a Conv3d stack and one fully
connected layer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

NUM_CELL_VALUES = 3  # 0 empty, 1 drill, 2 surface point
ENCODINGS = ("onehot", "embedding", "value", "counts")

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


def _count_channels(v: torch.Tensor, dim: int) -> torch.Tensor:
    """The "counts" encoding: uint8 cells (with a size-1 axis ``dim``) -> float, that axis 2 long:
    drill (cell == 1) and the number of surface points (cell - 1 where cell >= 2, else 0)."""
    return torch.cat([(v == 1).float(), (v.float() - 1.0).clamp_(min=0.0)], dim=dim)  # 0, 1 -> 0 points


def conv_output_size(size: Sequence[int], kernel: int, stride: int, padding: int) -> list[int]:
    """Cells per axis after one Conv3d: (n + 2 p - k) // s + 1."""
    return [(int(n) + 2 * padding - kernel) // stride + 1 for n in size]


def input_channels(encoding: str, embedding_dim: int) -> int:
    """Input channels of the conv stack for an ``encoding`` (``GridEncoder``): 2 for onehot / counts (the
    drill's and the surface's), 1 for value, ``embedding_dim`` for embedding."""
    if encoding in ("onehot", "counts"):
        return NUM_CELL_VALUES - 1
    if encoding == "value":
        return 1
    return int(embedding_dim)


def per_layer(value: int | Sequence[int], n: int, name: str) -> list[int]:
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
            point = 2; the cheapest on CPU, where the float conversion of the grid dominates)
            or "counts" (2 channels: cell == 1, and the number of surface points, cell - 1 where
            cell >= 2; on a binary grid the same as "onehot"; for a counting view).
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
        kernels = per_layer(kernel_sizes, n, "kernel_sizes")
        strides_ = per_layer(strides, n, "strides")
        paddings_ = per_layer(paddings, n, "paddings")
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
            size = conv_output_size(size, k, s, p)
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
        return input_channels(self.encoding, 0 if self.embedding is None else self.embedding.embedding_dim)

    def channels_of(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8[B, X, Y, Z] -> float32[B, C, X, Y, Z] input channels."""
        if self.encoding == "value":
            return obs.unsqueeze(1).float()
        if self.encoding == "onehot":
            # one-hot without the "empty" channel: empty cells carry no signal
            values = torch.arange(1, NUM_CELL_VALUES, device=obs.device, dtype=obs.dtype)
            return (obs.unsqueeze(1) == values.view(1, -1, 1, 1, 1)).float()
        if self.encoding == "counts":
            return _count_channels(obs.unsqueeze(1), dim=1)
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
        else:  # Conv3d: as fast at a rollout step's batch, and GAE's vmap over the batch needs it
            x = self.conv(self.channels_of(obs))
        return self.fc(x).reshape(*batch, self.feature_dim)

    def _patch_forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The conv stack for kernel = stride, padding 0, as one matmul per layer (uint8[B, X, Y, Z] in).

        Such a Conv3d tiles its input into disjoint k^3 patches and applies one affine map to
        each: out = W @ patch + b. Composed over L layers, output cell m of the last layer reads
        input cell x = ((m k_L + j_L) k_{L-1} + j_{L-1}) ... k_1 + j_1 on every axis (cells
        beyond the last whole patch are dropped, as Conv3d does). So one permutation of the
        uint8 grid, to [B, m_L, j_L, ..., j_2, j_1] (each j a (x, y, z) triple), lays out every
        layer's patches contiguously: layer l's outputs, rows [..., j_l] x channels, reshape to
        layer l+1's patches without a copy. Weights are read in (kx, ky, kz, c) order to match.
        The permutation moves uint8 (a quarter of float's bytes), and whole k1z runs of z cells
        as one 2/4/8-byte word where it can. Returns Conv3d's layout float[B, C, X', Y', Z'],
        so ``fc`` is unchanged.

        Layer 1 is sparse: with the "value", "onehot" and "counts" encodings an empty patch has input 0
        and output act(b) exactly, so only non-empty patches (about 1 in 8 in a PPO batch of the
        CPU preset) are converted to float and multiplied; the rest are filled with act(b).
        """
        mods = list(self.conv)
        convs = mods[::2]
        kernels = [tuple(c.kernel_size) for c in convs]
        b = obs.shape[0]
        # m_L per axis, and the cells used: m_L * prod(k_l)
        out_size = list(self.conv_out_shape[1:])
        span = [math.prod(k[a] for k in kernels) for a in range(3)]
        used = [m * s for m, s in zip(out_size, span, strict=True)]
        obs = obs[:, : used[0], : used[1], : used[2]].contiguous()  # no copy when nothing is cropped
        # innermost k1z cells as one machine word (the permutation then moves words, not bytes)
        word = {2: torch.int16, 4: torch.int32, 8: torch.int64}.get(kernels[0][2])
        if word is not None and obs.storage_offset() % kernels[0][2] == 0:
            x = obs.view(word)
            zk = kernels[1:]
        else:
            x = obs
            zk = kernels
        # axis a of length used[a] -> (m_L, k_L, ..., k_1): dims ordered outermost first
        shape = [b]
        ax_dims: list[list[int]] = []
        for a in range(3):
            ks = [k[a] for k in reversed(kernels if a < 2 else zk)]
            ax_dims.append(list(range(len(shape), len(shape) + 1 + len(ks))))
            shape += [out_size[a], *ks]
        x = x.reshape(shape)
        n_layers = len(kernels)
        order = [0] + [ax_dims[a][0] for a in range(3)]
        for l in range(n_layers):  # j_L first ... j_1 last
            for a in range(3):
                if 1 + l < len(ax_dims[a]):
                    order.append(ax_dims[a][1 + l])
        x = x.permute(order).contiguous()
        if x.dtype != torch.uint8:
            x = x.view(torch.uint8)
        k1 = math.prod(kernels[0])
        patches = x.reshape(-1, k1)  # [rows, k1^3] uint8, rows = B * all patch positions
        y = self._first_layer(patches, convs[0], mods[1])
        for conv, act in zip(convs[1:], mods[3::2], strict=True):
            w = conv.weight.permute(0, 2, 3, 4, 1).reshape(conv.out_channels, -1)  # (kx, ky, kz, c)
            y = act(nn.functional.linear(y.reshape(-1, w.shape[1]), w, conv.bias))
        return y.reshape(b, *out_size, -1).permute(0, 4, 1, 2, 3)

    def _patch_channels(self, patches: torch.Tensor) -> torch.Tensor:
        """uint8[R, k^3] patches -> float[R, k^3 * C] layer-1 input in (kx, ky, kz, c) order."""
        if self.encoding == "value":
            return patches.float()
        if self.encoding == "onehot":
            values = torch.arange(1, NUM_CELL_VALUES, device=patches.device, dtype=patches.dtype)
            return (patches.unsqueeze(-1) == values).flatten(1).float()
        if self.encoding == "counts":
            return _count_channels(patches.unsqueeze(-1), dim=-1).flatten(1)
        return self.embedding(patches.long()).flatten(1)

    def _first_layer(self, patches: torch.Tensor, conv: nn.Conv3d, act: nn.Module) -> torch.Tensor:
        """uint8[R, k^3] -> float[R, C1]: act(W x + b) per patch, only non-empty patches multiplied."""
        w = conv.weight.permute(0, 2, 3, 4, 1).reshape(conv.out_channels, -1)
        # dense where empty cells are not zero inputs, and off the CPU (nonzero() would sync the GPU
        # every minibatch, and a GPU matmul of the whole batch is cheap)
        idx = None
        if self.encoding != "embedding" and patches.shape[1] % 8 == 0 and patches.device.type == "cpu":
            idx = patches.view(torch.int64).ne(0).any(-1).nonzero().squeeze(1)  # patches with a cell
        if idx is None or idx.numel() > patches.shape[0] // 2:  # dense (then also the cheaper one)
            return act(nn.functional.linear(self._patch_channels(patches), w, conv.bias))
        y = act(nn.functional.linear(self._patch_channels(patches[idx]), w, conv.bias))
        empty = act(conv.bias)  # W @ 0 + b
        return empty.expand(patches.shape[0], -1).index_put((idx,), y)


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
