"""Builds a random torchvision VGG16, saves its state dict (safetensors, torchvision names), a
fixed input and its conv5_3 output (features[:29]: no final ReLU), for quarry's loader test.

usage: vgg16.py OUT_DIR
"""
import sys

import torch
import torchvision
from safetensors.torch import save_file

torch.manual_seed(0)
m = torchvision.models.vgg16(weights=None).eval()
x = torch.randn(2, 3, 64, 80)
with torch.no_grad():
    y = m.features[:29](x)
out = sys.argv[1]
save_file({k: v.contiguous() for k, v in m.state_dict().items()}, f"{out}/vgg16.safetensors")
save_file({"input": x.contiguous(), "conv5_3": y.contiguous()}, f"{out}/io.safetensors")
