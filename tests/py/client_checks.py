"""A python rank that checks the client's contract instead of training (tests/python.rs):
zero copy (the image tensor's storage is the shared-memory sample), the borrowing rule,
split's shapes, publish and report. Writes what it found to $QUARRY_LOG_DIR/checks-<rank>.json.
"""
import json
import os

import torch

import quarry


def mapping_of(address):
    """The /proc/self/maps line whose range holds `address`."""
    with open("/proc/self/maps") as f:
        for line in f:
            lo, hi = (int(x, 16) for x in line.split()[0].split("-"))
            if lo <= address < hi:
                return line.strip()
    return None


def main():
    client = quarry.attach()
    out = {"rank": client.rank, "world_size": client.world_size, "steps": [], "zero_copy": True, "maps": []}
    for step in client:
        images = step.images
        b, h, w, c = images.shape
        assert images.dtype == torch.uint8 and c == 3 and b == step.n_tuples * step.images_per_tuple
        if images.data_ptr() != step.address:
            out["zero_copy"] = False
        m = mapping_of(images.data_ptr())
        out["maps"].append(m)
        # The borrowing rule: no release while a view lives (the view stays valid), and at once
        # without one.
        out["release_with_view"] = step.release()
        out["view_still_reads"] = int(images[0, 0, 0, 0]) == int(step.images[0, 0, 0, 0])
        desc = torch.nn.functional.normalize(images.float().flatten(1)[:, :64], dim=1)
        a, p, n, o, dist = step.split(desc)
        out["split"] = [list(a.shape), list(p.shape), list(n.shape), o is None, list(dist.shape)]
        out["rows_sent"] = client.publish(step.ids, desc, step.number)
        client.report(step.number, loss=float(step.number))
        out["steps"].append(step.number)
        del images
        out["release_without_view"] = step.release()
        try:
            step.images
            out["released_still_readable"] = True
        except BufferError as e:
            out["after_release"] = str(e)
    out["state"] = client.state_dict()
    with open(os.path.join(os.environ["QUARRY_LOG_DIR"], f"checks-{client.rank}.json"), "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main()
