#!/usr/bin/env python3
"""Independent NumPy reference for alignsim's ResNet-18 backbone (eval-mode BatchNorm).

Writes tests/fixtures/resnet18_reference.json: the pooled 512-d features of a small fixture
input under deterministic weights that tests/issue_8_backbone.rs rebuilds from the same
formula. Run from the repository root (needs numpy):

    python3 tools/resnet18_reference.py

The forward is written from torchvision's definition (conv 7x7/2 + BN + ReLU, max pool 3x3/2
padding 1, four stages of two basic blocks, 1x1/2 projection shortcuts, global average pool),
in float64 with im2col convolutions; nothing is shared with the Rust code but the formula.
"""

import json
import math
import os

import numpy as np


def specs():
    """(name, shape) in the order alignsim lists them."""
    out = [("conv1.weight", (64, 3, 7, 7))]
    out += bn("bn1", 64)
    c_in = 64
    for layer, c_out in [(1, 64), (2, 128), (3, 256), (4, 512)]:
        for block in range(2):
            stride = 2 if layer > 1 and block == 0 else 1
            p = f"layer{layer}.{block}"
            out.append((f"{p}.conv1.weight", (c_out, c_in, 3, 3)))
            out += bn(f"{p}.bn1", c_out)
            out.append((f"{p}.conv2.weight", (c_out, c_out, 3, 3)))
            out += bn(f"{p}.bn2", c_out)
            if stride != 1 or c_in != c_out:
                out.append((f"{p}.downsample.0.weight", (c_out, c_in, 1, 1)))
                out += bn(f"{p}.downsample.1", c_out)
            c_in = c_out
    return out


def bn(name, c):
    return [(f"{name}.{k}", (c,)) for k in ("weight", "bias", "running_mean", "running_var")]


def uniform(n, k):
    """n values in [-1, 1): a multiplicative integer hash of (element, tensor), exact in any
    language (no floating-point functions whose last bit could differ)."""
    i = np.arange(n, dtype=np.uint64)
    h = (i * np.uint64(2654435761) + np.uint64(k * 97531 + 12345)) % np.uint64(2**32)
    return h.astype(np.float64) / 2**31 - 1.0


def tensor(k, name, shape):
    """Deterministic values: a function of the tensor's position k and the element index."""
    n = int(np.prod(shape))
    s = uniform(n, k)
    if name.endswith("running_var"):
        v = 0.5 + 0.5 * np.abs(s)
    elif name.endswith("running_mean"):
        v = 0.1 * s
    elif name.endswith(".bias"):
        v = 0.1 * s
    elif len(shape) == 1:  # BatchNorm weight
        v = 0.6 + 0.2 * s
    else:
        fan_in = shape[1] * shape[2] * shape[3]
        v = math.sqrt(3.0 / fan_in) * s
    # The model stores float32: round exactly as the Rust side does.
    return v.astype(np.float32).astype(np.float64).reshape(shape)


def fixture_input():
    return (2.0 * uniform(2 * 3 * 64 * 64, 1000)).astype(np.float32).astype(np.float64).reshape(2, 3, 64, 64)


def conv(x, w, stride, pad):
    b, c, h, wd = x.shape
    o, _, kh, kw = w.shape
    xp = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    oh = (h + 2 * pad - kh) // stride + 1
    ow = (wd + 2 * pad - kw) // stride + 1
    cols = np.empty((b, c, kh, kw, oh, ow))
    for dy in range(kh):
        for dx in range(kw):
            cols[:, :, dy, dx] = xp[:, :, dy : dy + stride * oh : stride, dx : dx + stride * ow : stride]
    cols = cols.reshape(b, c * kh * kw, oh * ow)
    return np.einsum("ok,bkp->bop", w.reshape(o, -1), cols).reshape(b, o, oh, ow)


def batch_norm(x, p, name):
    g, beta = p[f"{name}.weight"], p[f"{name}.bias"]
    mean, var = p[f"{name}.running_mean"], p[f"{name}.running_var"]
    shape = (1, -1, 1, 1)
    return (x - mean.reshape(shape)) / np.sqrt(var.reshape(shape) + 1e-5) * g.reshape(shape) + beta.reshape(shape)


def max_pool(x):
    xp = np.pad(x, ((0, 0), (0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    b, c, h, w = x.shape
    oh, ow = (h + 2 - 3) // 2 + 1, (w + 2 - 3) // 2 + 1
    out = np.full((b, c, oh, ow), -np.inf)
    for dy in range(3):
        for dx in range(3):
            out = np.maximum(out, xp[:, :, dy : dy + 2 * oh : 2, dx : dx + 2 * ow : 2])
    return out


def forward(x, p):
    relu = lambda v: np.maximum(v, 0.0)
    x = relu(batch_norm(conv(x, p["conv1.weight"], 2, 3), p, "bn1"))
    x = max_pool(x)
    c_in = 64
    for layer, c_out in [(1, 64), (2, 128), (3, 256), (4, 512)]:
        for block in range(2):
            stride = 2 if layer > 1 and block == 0 else 1
            q = f"layer{layer}.{block}"
            y = relu(batch_norm(conv(x, p[f"{q}.conv1.weight"], stride, 1), p, f"{q}.bn1"))
            y = batch_norm(conv(y, p[f"{q}.conv2.weight"], 1, 1), p, f"{q}.bn2")
            if stride != 1 or c_in != c_out:
                s = batch_norm(conv(x, p[f"{q}.downsample.0.weight"], stride, 0), p, f"{q}.downsample.1")
            else:
                s = x
            x = relu(y + s)
            c_in = c_out
    return x.mean(axis=(2, 3))


def main():
    params = {name: tensor(k, name, shape) for k, (name, shape) in enumerate(specs())}
    out = forward(fixture_input(), params)
    path = os.path.join("tests", "fixtures", "resnet18_reference.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(
            {
                "generator": "tools/resnet18_reference.py (NumPy float64, eval-mode BatchNorm)",
                "input_shape": [2, 3, 64, 64],
                "features": out.tolist(),
            },
            f,
        )
    print(f"wrote {path}: features {out.shape}, mean {out.mean():.6f}")


if __name__ == "__main__":
    main()
