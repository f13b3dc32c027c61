"""A python rank that checks the client's contract instead of training (tests/python.rs):
zero copy (the image tensor's storage is the shared-memory sample), the borrowing rule,
split's shapes, publish and report. Writes what it found to $QUARRY_LOG_DIR/checks-<rank>.json.
"""
import json
import os
import warnings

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
        # In-place writes into the read-only pixels are refused, the pixels stay as they were,
        # and a copy is free to write.
        before = int(images.sum())
        refused = []
        for name, write in [
            ("div_", lambda: images.div_(255)),
            ("view zero_", lambda: images[0].zero_()),
            ("setitem", lambda: images.__setitem__((0, 0, 0, 0), 7)),
            ("out=", lambda: torch.add(images, 1, out=images)),
            ("permuted fill_", lambda: images.permute(0, 3, 1, 2).fill_(0)),
        ]:
            try:
                write()
            except RuntimeError as e:
                if "read-only" in str(e):
                    refused.append(name)
        try:
            images += 1
        except RuntimeError:
            refused.append("+=")
        out["in_place_refused"] = refused
        out["numpy_writeable"] = bool(images.numpy().flags.writeable)
        out["pixels_unchanged"] = int(images.sum()) == before
        out["copy_writes"] = bool((images.float().div_(255) <= 1).all())
        out["warning_filter_global"] = any("not writable" in str(f[1]) for f in warnings.filters)
        # The native release cannot free pixels a tensor views, even a view of a view.
        part = images[1:].flatten()
        try:
            step._native.release()
            out["native_release_with_view"] = "freed"
        except BufferError as e:
            out["native_release_with_view"] = str(e)
        # The borrowing rule: no release while a view lives (the view stays valid), and at once
        # without one.
        out["release_with_view"] = step.release()
        del images
        out["release_with_only_a_view_of_a_view"] = step.release()
        out["view_of_view_reads"] = int(part[0]) == int(step.images[1, 0, 0, 0])
        del part
        images = step.images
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
