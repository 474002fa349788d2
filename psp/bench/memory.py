"""Memory a training preset needs, estimated before anything is built, and the memory the machine has free.

The estimate (bytes) is the sum of
    base      ``BASE_BYTES``: torch, torchrl, the anatomy, the models (what the process holds before a batch)
    batch     frames_per_batch x obs cells x 2 bytes (the uint8 observation and next observation of the batch)
    peak pass the larger of
              GAE: torchrl's GAE stacks the batch's observations and next observations and runs the value network
                   over all 2 x frames_per_batch at once (no gradient): the largest float32 input + output of one
                   layer of the conv stack, x 2 x frames_per_batch x 4 bytes;
              update: a minibatch through the policy's and the ensemble's encoders with gradients: every layer's
                   float32 activations, twice (kept for the backward, then their gradients), x 2 encoders.
``BASE_BYTES`` is calibrated on the CPU preset (2.7 GB peak resident, measured, less its modelled batch and GAE
terms); ``python -m psp.bench train`` prints the estimate beside the measured peak of each preset. For the paper
preset (100 x 100 x 20 observation) it comes to about 65 GB, the GAE pass alone about 61 GB.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

BASE_BYTES = 1.4e9  # python, torch, torchrl, anatomy, models, collector: calibrated on the cpu preset
FLOAT = 4


def layer_elements(grid: Sequence[int], in_channels: int, channels: Sequence[int], kernels: Sequence[int],
                   strides: Sequence[int], paddings: Sequence[int]) -> list[int]:
    """Elements per sample of the conv stack's input and of each layer's output, [input, layer 1, ...]."""
    from psp.models.encoder import conv_output_size

    size = [int(n) for n in grid]
    out = [in_channels * math.prod(size)]
    for c, k, s, p in zip(channels, kernels, strides, paddings, strict=True):
        size = conv_output_size(size, int(k), int(s), int(p))
        out.append(int(c) * math.prod(size))
    return out


def train_bytes(cfg) -> dict[str, float]:
    """{"base", "batch", "gae", "update", "total"} bytes of one training batch of ``cfg`` (a composed TrainConfig:
    env.obs_shape, model.encoder, algo.frames_per_batch, algo.minibatch_size)."""
    from psp.models.encoder import input_channels, per_layer

    enc = cfg.model.encoder
    n = len(enc.channels)
    layers = [per_layer(v if isinstance(v, int) else list(v), n, name) for v, name in
              ((enc.kernel_sizes, "kernel_sizes"), (enc.strides, "strides"), (enc.paddings, "paddings"))]
    acts = layer_elements(cfg.env.obs_shape, input_channels(str(enc.encoding), int(enc.embedding_dim)),
                          list(enc.channels), *layers)
    frames, mb = int(cfg.algo.frames_per_batch), int(cfg.algo.minibatch_size)
    cells = math.prod(int(c) for c in cfg.env.obs_shape)
    est = {"base": BASE_BYTES, "batch": 2.0 * frames * cells,
           "gae": 2.0 * frames * FLOAT * max(a + b for a, b in zip(acts, acts[1:], strict=False)),
           "update": 2.0 * 2.0 * min(mb, frames) * FLOAT * sum(acts)}
    est["total"] = est["base"] + est["batch"] + max(est["gae"], est["update"])
    return est


def available_bytes(device: torch.device) -> int:
    """Free memory for a run on ``device``: the GPU's free memory (``torch.cuda.mem_get_info``), else the
    kernel's MemAvailable (``/proc/meminfo``; on a system without it, unlimited)."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 2**63 - 1


def peak_rss_bytes() -> int:
    """This process's peak resident memory so far (Linux ``ru_maxrss`` is in KiB)."""
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
