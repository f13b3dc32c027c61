"""Independent reference for quarry's losses, written with python torch from the paper's
definitions (squared Euclidean distances on L2-normalised descriptors, mean over tuples).

usage: losses.py IN.safetensors OUT.safetensors
IN holds f64 tensors a (T,D), p (T,P,D), n (T,N,D), o (T,D), dist (T,P). OUT gets, for every
loss, `<name>.value` and `<name>.grad_<a|p|n|o>`.
"""
import sys

import torch
from safetensors.torch import load_file, save_file

M1, M2, LAM, FMAX2, DMAX, HUBER, RANK, VMARGIN = 0.1, 0.2, 0.5, 2.0, 10.0, 0.1, 10, 0.1


def d2(x, y):
    # x (T,K,D), y (T,D) -> (T,K)
    return ((x - y[:, None, :]) ** 2).sum(-1)


def triplet_like(a, p, n, o, dist, closest=True, lazy=False, quad=False):
    dp = d2(p, a)
    dplus = dp.min(1).values if closest else dp.max(1).values
    h = torch.relu(M1 + dplus[:, None] - d2(n, a))
    per = h.max(1).values if lazy else h.sum(1)
    if quad:
        h2 = torch.relu(M2 + dplus[:, None] - d2(n, o))
        per = per + (h2.max(1).values if lazy else h2.sum(1))
    return per.mean()


def distance_term(a, p, dist, huber):
    f = d2(p, a) / FMAX2
    m = dist ** 2 / DMAX ** 2
    if huber:
        return torch.nn.functional.huber_loss(f, m, delta=HUBER)
    return ((f - m) ** 2).mean()


def volume(a, p, n, form):
    def top(s):
        sv = torch.linalg.svdvals(s)[:, :RANK]
        return torch.log(sv.clamp_min(1e-12)).sum(-1) if form == "log" else sv.prod(-1)

    v = top(p - a[:, None, :]) - top(n - a[:, None, :]) + VMARGIN
    if form == "hinged":
        v = torch.relu(v)
    return v.mean()


LOSSES = {
    "triplet": lambda a, p, n, o, d: triplet_like(a, p, n, o, d),
    "quadruplet": lambda a, p, n, o, d: triplet_like(a, p, n, o, d, quad=True),
    "lazy-triplet": lambda a, p, n, o, d: triplet_like(a, p, n, o, d, lazy=True),
    "lazy-quadruplet": lambda a, p, n, o, d: triplet_like(a, p, n, o, d, lazy=True, quad=True),
    "evil-triplet": lambda a, p, n, o, d: triplet_like(a, p, n, o, d, closest=False),
    "evil-quadruplet": lambda a, p, n, o, d: triplet_like(a, p, n, o, d, closest=False, quad=True),
    "triplet-distance": lambda a, p, n, o, d: triplet_like(a, p, n, o, d) + LAM * distance_term(a, p, d, False),
    "triplet-huber": lambda a, p, n, o, d: triplet_like(a, p, n, o, d) + LAM * distance_term(a, p, d, True),
    "volume": lambda a, p, n, o, d: volume(a, p, n, "plain"),
    "volume-log": lambda a, p, n, o, d: volume(a, p, n, "log"),
    "volume-hinged": lambda a, p, n, o, d: volume(a, p, n, "hinged"),
}


def main():
    t = load_file(sys.argv[1])
    out = {}
    for name, fn in LOSSES.items():
        xs = {k: t[k].clone().requires_grad_(True) for k in "apno"}
        value = fn(xs["a"], xs["p"], xs["n"], xs["o"], t["dist"])
        value.backward()
        out[f"{name}.value"] = value.detach().reshape(1)
        for k in "apno":
            g = xs[k].grad
            out[f"{name}.grad_{k}"] = torch.zeros_like(xs[k]) if g is None else g
    save_file(out, sys.argv[2])


if __name__ == "__main__":
    main()
