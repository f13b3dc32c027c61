#!/usr/bin/env python
"""Trains a place-recognition network on a quarry run's mined tuples, data-parallel with
torch.distributed (DDP): VGG16 + NetVLAD from torchvision with the paper's volume loss, or a
small CNN that trains on the CPU.

Started by `quarry launch` once per rank (`[trainer] kind = "python"`, `ranks = R`, see
deploy/python.toml and deploy/python-vgg.toml); the launcher sets RANK, WORLD_SIZE, MASTER_ADDR
and MASTER_PORT as torchrun does, and the run's QUARRY_* variables that `quarry.attach()` reads.
Settings come from the spec's `[python]` table (below: defaults), overridden by flags.

Every rank trains the steps s with s mod R == rank; DDP averages the gradients, so R ranks of
2 tuples train like one process with 2R tuples a step. Rank 0 writes the checkpoints the
launcher's `--resume` continues from.
"""
import argparse
import hashlib
import json
import os
import time

import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F

import quarry

DEFAULTS = {
    "arch": "small",  # small | vgg16-netvlad
    "loss": "volume-log",  # any name of quarry.losses.LOSSES
    "lr": 1e-4,
    "device": "auto",  # cpu | cuda | auto
    "clusters": 64,  # NetVLAD
    "pretrained": "",  # torchvision VGG16 weights (a .pth state dict), or "" for random
    "param_log": False,  # write a digest of the parameters after every step (tests)
    "accumulate": 1,  # consecutive steps per optimizer step (one process standing for R ranks)
}


class NetVLAD(nn.Module):
    """NetVLAD (Arandjelović et al.): soft-assignment to K clusters, residuals summed per
    cluster, intra-normalised, flattened and L2-normalised."""

    def __init__(self, clusters, dim):
        super().__init__()
        self.assign = nn.Conv2d(dim, clusters, kernel_size=1, bias=True)
        self.centroids = nn.Parameter(torch.rand(clusters, dim))

    def forward(self, x):
        n, c = x.shape[:2]
        x = F.normalize(x, dim=1)
        a = F.softmax(self.assign(x).flatten(2), dim=1)  # (N, K, HW)
        x = x.flatten(2)  # (N, C, HW)
        v = torch.einsum("nkp,ncp->nkc", a, x) - a.sum(-1, keepdim=True) * self.centroids[None]
        v = F.normalize(v, dim=2).flatten(1)
        return F.normalize(v, dim=1)


class VggNetVLAD(nn.Module):
    """VGG16's convolutions up to conv5_3 (no last ReLU and pool, as in NetVLAD) + NetVLAD."""

    def __init__(self, clusters, pretrained):
        super().__init__()
        import torchvision

        vgg = torchvision.models.vgg16(weights=None)
        if pretrained:
            vgg.load_state_dict(torch.load(pretrained, map_location="cpu"))
        self.features = vgg.features[:-2]
        self.pool = NetVLAD(clusters, 512)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))

    def forward(self, images):
        x = images.permute(0, 3, 1, 2).float().div_(255.0)
        return self.pool(self.features((x - self.mean) / self.std))


class Small(nn.Module):
    """A small CNN for the CPU: per-image standardisation, |conv|, two strided convs, mean pool,
    a linear head, L2-normalised."""

    def __init__(self, dim=256):
        super().__init__()
        self.c1 = nn.Conv2d(3, 16, 5, stride=2, padding=2)
        self.c2 = nn.Conv2d(16, 32, 3, stride=2, padding=1)
        self.c3 = nn.Conv2d(32, 64, 3, stride=2, padding=1)
        self.head = nn.Linear(64 * 4 * 4, dim)

    def forward(self, images):
        x = images.permute(0, 3, 1, 2).float()
        x = (x - x.mean((1, 2, 3), keepdim=True)) / x.std((1, 2, 3), keepdim=True).clamp_min(1e-3)
        x = torch.abs(self.c1(x))
        x = F.relu(self.c3(F.relu(self.c2(x))))
        x = F.adaptive_avg_pool2d(x, 4).flatten(1)
        return F.normalize(self.head(x), dim=1)


def settings(client):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    spec = dict(DEFAULTS, **client.spec.get("python", {}))
    for k, v in DEFAULTS.items():
        kind = (lambda s: s.lower() in ("1", "true", "yes")) if isinstance(v, bool) else type(v)
        p.add_argument("--" + k.replace("_", "-"), type=kind, default=spec[k])
    return p.parse_args()


def param_digest(model):
    h = hashlib.sha256()
    for t in model.state_dict().values():
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def main():
    client = quarry.attach()
    args = settings(client)
    device = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    distributed = client.world_size > 1
    if distributed:
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
    torch.manual_seed(int(os.environ.get("QUARRY_SEED", "0")))
    net = (VggNetVLAD(args.clusters, args.pretrained) if args.arch == "vgg16-netvlad" else Small()).to(device)
    model = nn.parallel.DistributedDataParallel(net) if distributed else net
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    saved = quarry.load_checkpoint(client, map_location=device)
    if saved is not None:
        net.load_state_dict(saved["model"])
        opt.load_state_dict(saved["optimizer"])
    log_dir = os.environ["QUARRY_LOG_DIR"]
    log = open(os.path.join(log_dir, f"python-{client.rank}.jsonl"), "a")
    print(f"rank {client.rank}/{client.world_size}: {args.arch} on {device}, loss {args.loss}, lr {args.lr}", flush=True)
    t0, n, pending = time.time(), 0, []
    for step in client:
        x = step.images.to(device, non_blocking=True)
        desc = model(x)
        a, p, neg, o, d = step.split(desc)
        loss = quarry.losses.loss(args.loss, a, p, neg, o, d)
        (loss / args.accumulate).backward()
        client.publish(step.ids, desc, step.number)
        pending.append((step.number, loss.item(), step.ids.tolist()))
        if len(pending) < args.accumulate:
            continue
        opt.step()
        opt.zero_grad(set_to_none=True)
        for number, value, ids in pending:
            client.report(number, loss=value)
            rec = {"step": number, "loss": value, "ids": ids, "stall": client.stall_fraction}
            if args.param_log:
                rec["params"] = param_digest(net)
            log.write(json.dumps(rec) + "\n")
        log.flush()
        last = pending[-1][0]
        pending.clear()
        n += 1
        if client.checkpoint_due(last):
            quarry.save_checkpoint(client, {"model": net.state_dict(), "optimizer": opt.state_dict()})
    if client.rank == 0:
        torch.save(net.state_dict(), os.path.join(log_dir, "final-params.pt"))
    dt = time.time() - t0
    print(f"rank {client.rank}: {n} optimizer steps in {dt:.1f} s, input stall {100 * client.stall_fraction:.1f}%", flush=True)
    if distributed:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
