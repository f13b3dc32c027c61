"""The networks quarry trains, in PyTorch: `load(dir)` rebuilds a network `quarry export` wrote
(`config.json` + `model.safetensors`, torchvision naming) and loads its weights. The module
takes uint8 images (N, H, W, 3) RGB, as quarry's decoders give them, and returns the same
L2-normalised descriptors as quarry's own (tch) network::

    model = quarry.models.load("exported/")
    desc = model(images)        # (N, D)

`model.input_size` is the (width, height) the network trained at (None when the checkpoint did
not record it: the store's size); give it images of that size for the descriptors quarry gives.
"""
import json
import os

import torch
from torch import nn
import torch.nn.functional as F

__all__ = ["load", "Network", "NetVLAD"]


def _l2n(x, dim):
    return x / x.norm(p=2, dim=dim, keepdim=True).clamp_min(1e-12)


class _Abs(nn.Module):
    """|x|: the small CNN's first rectifier (either contrast polarity alike)."""

    def forward(self, x):
        return x.abs()


class NetVLAD(nn.Module):
    """Soft-assignment of L2-normalised local features to K centroids, residual sums,
    intra-normalisation, flattening, L2-normalisation (quarry's `NetVlad`)."""

    def __init__(self, dim, clusters):
        super().__init__()
        self.centroids = nn.Parameter(torch.zeros(clusters, dim))
        self.assign = nn.Conv2d(dim, clusters, 1, bias=True)

    def forward(self, x):
        x = _l2n(x, 1)
        b = x.shape[0]
        a = self.assign(x).flatten(2).softmax(1)  # (B, K, N)
        xf = x.flatten(2)  # (B, D, N)
        vlad = a.bmm(xf.transpose(1, 2)) - a.sum(2, keepdim=True) * self.centroids.unsqueeze(0)
        return _l2n(_l2n(vlad, 2).reshape(b, -1), 1)


class Network(nn.Module):
    """A quarry network from its layout (`config.json`'s "layout")."""

    def __init__(self, layout):
        super().__init__()
        self.layout = layout
        layers, last = [], len(layout["convs"]) - 1
        for k, (index, cin, cout) in enumerate(layout["convs"]):
            if len(layers) != index:
                raise ValueError(f"conv {k} sits at features.{index}, the layout builds features.{len(layers)}")
            layers.append(nn.Conv2d(cin, cout, 3, padding=1))
            if k == 0 and layout["abs_first"]:
                layers.append(_Abs())
            elif k != last:
                layers.append(nn.ReLU(inplace=False))
            if index in layout["pool_after"]:
                layers.append(nn.MaxPool2d(2))
        self.features = nn.Sequential(*layers)
        clusters = layout["netvlad_clusters"]
        self.netvlad = NetVLAD(layout["convs"][-1][2], clusters) if clusters else None
        self.register_buffer("mean", torch.tensor(layout["mean"]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(layout["std"]).view(1, 3, 1, 1), persistent=False)

    def preprocess(self, images):
        """uint8 (N, H, W, 3) to the network's float NCHW input."""
        x = images.to(self.mean.device).permute(0, 3, 1, 2).float() / 255.0
        x = (x - self.mean) / self.std
        kind = self.layout["preprocess"]
        if kind == "quarter-standardised":
            x = F.avg_pool2d(x, 4)
            mean = x.mean(dim=(2, 3), keepdim=True)
            std = x.std(dim=(2, 3), keepdim=True, unbiased=True).clamp_min(1e-3)
            x = (x - mean) / std
        elif kind == "imagenet-180x240":
            if tuple(x.shape[2:]) != (180, 240):
                x = F.interpolate(x, size=(180, 240), mode="bilinear", align_corners=False)
        elif kind != "imagenet":
            raise ValueError(f"unknown preprocessing {kind!r}: a newer quarry wrote this export")
        return x

    def forward(self, images):
        f = self.features(self.preprocess(images))
        if self.netvlad is not None:
            return self.netvlad(f)
        return _l2n(f.flatten(1), 1)


def load(directory, device="cpu"):
    """The network `quarry export` wrote to `directory`, weights loaded, in eval mode."""
    from safetensors.torch import load_file

    with open(os.path.join(directory, "config.json")) as f:
        config = json.load(f)
    if config.get("format") != 1:
        raise ValueError(f"{directory}/config.json: export format {config.get('format')}, this package reads 1")
    net = Network(config["layout"])
    state = load_file(os.path.join(directory, "model.safetensors"))
    missing, unexpected = net.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{directory}: weights do not fit the layout (missing {missing}, unexpected {unexpected})")
    size = config.get("input_size")
    net.input_size = tuple(size) if size else None
    return net.to(device).eval()
