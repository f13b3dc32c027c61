"""The paper's losses in PyTorch, on L2-normalised descriptors of a step's tuples: triplet,
quadruplet, lazy and "evil" (farthest positive) variants, the distance and Huber terms, and the
volume loss in its plain, log and hinged forms, and the volume loss plus the triplet loss or
plus hinges on log distances (squared Euclidean distances, mean over tuples); beside them, as a
comparison, the multi-similarity loss current VPR training uses.

They are the same functions as the tch trainer's (`services/trainer/src/loss.rs`): its tests
(`services/trainer/tests/reference.rs`) run both on the same random and degenerate tuples and
compare values and gradients.

Shapes: a (T, D) anchors, p (T, P, D) positives, n (T, N, D) negatives, o (T, D) the
quadruplet's other negative, dist (T, P) the positives' distances to their anchors in metres.
`Step.split(descriptors)` gives them in this order.

Run as a script (`losses.py IN.safetensors OUT.safetensors`) it writes every loss's value and
gradients for the inputs a, p, n, o, dist in IN (the reference test's driver).
"""
import sys

import torch

#: Margins (triplet, quadruplet), the distance term's weight, the squared feature distance and
#: the metric distance it is scaled by, the Huber delta, the volume loss's rank and margin, and
#: the weight of volume-triplet's triplet term.
M1, M2, LAM, FMAX2, DMAX, HUBER, RANK, VMARGIN, TW = 0.1, 0.2, 0.5, 2.0, 10.0, 0.1, 10, 0.1, 1.0
#: Multi-similarity's positive and negative weights, similarity offset and pair-mining margin
#: (GSV-Cities' and MixVPR's settings).
MS_ALPHA, MS_BETA, MS_BASE, MS_EPS = 1.0, 50.0, 0.0, 0.1


def d2(x, y):
    """Squared distances of x (T, K, D) to y (T, D): (T, K)."""
    return ((x - y[:, None, :]) ** 2).sum(-1)


def triplet_like(a, p, n, o=None, dist=None, closest=True, lazy=False, quad=False):
    """Triplet (closest positive, summed hinges), lazy (max hinge), evil (farthest positive),
    and their quadruplet forms (a second hinge against o)."""
    dp = d2(p, a)
    dplus = dp.min(1).values if closest else dp.max(1).values
    h = torch.relu(M1 + dplus[:, None] - d2(n, a))
    per = h.max(1).values if lazy else h.sum(1)
    if quad:
        if o is None:
            raise ValueError("a quadruplet loss needs the other negative o ([mining] quadruplet = true)")
        h2 = torch.relu(M2 + dplus[:, None] - d2(n, o))
        per = per + (h2.max(1).values if lazy else h2.sum(1))
    return per.mean()


def distance_term(a, p, dist, huber):
    """Feature distances of positives, scaled, against their metric distances, scaled."""
    if dist is None:
        raise ValueError("the distance terms need the positives' distances (Step.split gives them)")
    f = d2(p, a) / FMAX2
    m = dist**2 / DMAX**2
    if huber:
        return torch.nn.functional.huber_loss(f, m, delta=HUBER)
    return ((f - m) ** 2).mean()


def ratio_hinges(a, p, n):
    """Summed hinges max(0, M1 + log d(a, closest positive) - log d(a, negative)), mean over tuples."""
    dplus = torch.log(d2(p, a).min(1).values.clamp_min(1e-12))
    return torch.relu(M1 + dplus[:, None] - torch.log(d2(n, a).clamp_min(1e-12))).sum(1).mean()


def volume(a, p, n, form="plain"):
    """The volume loss: product of the top singular values of P - a minus that of N - a
    (`form`: "plain"; "log", their log sum; "hinged", the plain form clipped at 0)."""
    if form not in ("plain", "log", "hinged"):
        raise ValueError(f"volume form {form!r}: use plain, log or hinged")

    def top(s):
        sv = torch.linalg.svdvals(s)[:, :RANK]
        return torch.log(sv.clamp_min(1e-12)).sum(-1) if form == "log" else sv.prod(-1)

    v = top(p - a[:, None, :]) - top(n - a[:, None, :]) + VMARGIN
    if form == "hinged":
        v = torch.relu(v)
    return v.mean()


def multi_similarity(a, p, n):
    """Multi-similarity (Wang et al. 2019) with its pair mining inside each tuple: with s = 1 -
    d2 / 2, a negative counts when s + MS_EPS exceeds the least similar positive's, a positive
    when s - MS_EPS falls below the most similar negative's; log(1 + sum exp(-alpha (s_p -
    base))) / alpha + log(1 + sum exp(beta (s_n - base))) / beta over the pairs that count."""
    sp, sn = 1 - d2(p, a) / 2, 1 - d2(n, a) / 2
    keep_n = sn + MS_EPS > sp.min(1, keepdim=True).values
    keep_p = sp - MS_EPS < sn.max(1, keepdim=True).values

    def soft(x, keep):
        x = torch.where(keep, x, torch.full_like(x, float("-inf")))
        return torch.logsumexp(torch.cat([torch.zeros_like(x[:, :1]), x], 1), 1)

    pos = soft(-MS_ALPHA * (sp - MS_BASE), keep_p) / MS_ALPHA
    return (pos + soft(MS_BETA * (sn - MS_BASE), keep_n) / MS_BETA).mean()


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
    # The volume loss plus TW x the triplet loss (the hinges keep every negative beyond the
    # closest positive, which the volume terms alone do not).
    "volume-triplet": lambda a, p, n, o, d: volume(a, p, n, "plain") + TW * triplet_like(a, p, n),
    "volume-triplet-log": lambda a, p, n, o, d: volume(a, p, n, "log") + TW * triplet_like(a, p, n),
    # The same with hinges on log distances (scale-free, like the log volume loss).
    "volume-ratio": lambda a, p, n, o, d: volume(a, p, n, "plain") + TW * ratio_hinges(a, p, n),
    "volume-ratio-log": lambda a, p, n, o, d: volume(a, p, n, "log") + TW * ratio_hinges(a, p, n),
    "multi-similarity": lambda a, p, n, o, d: multi_similarity(a, p, n),
}


def loss(name, a, p, n, o=None, dist=None):
    """The loss `name` (a key of LOSSES, the names of the spec's `[trainer] loss`, with
    volume-log, volume-hinged, volume-triplet-log and volume-ratio-log for the other volume
    forms)."""
    try:
        fn = LOSSES[name]
    except KeyError:
        raise ValueError(f"loss {name!r}: use one of {', '.join(LOSSES)}") from None
    return fn(a, p, n, o, dist)


def main():
    from safetensors.torch import load_file, save_file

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
