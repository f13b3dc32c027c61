#!/usr/bin/env python
"""A null trainer in Python: reads every step through the quarry client and touches every pixel
(a sum over the zero-copy view), as the Rust null trainer checksums them, then reports the step.
`quarry bench pipeline` runs it beside the Rust null trainer to measure what the client costs.
"""
import torch

import quarry


def main():
    client = quarry.attach()
    total = 0
    for step in client:
        flat = step.images.view(-1)
        # Read as 8-byte words (a sum of bytes takes torch 20x longer than the memory pass).
        n8 = flat.numel() // 8 * 8
        total += int(flat[:n8].view(torch.int64).sum()) + int(flat[n8:].sum())
        client.report(step.number)
    print(f"rank {client.rank}: pixel sum {total}, input stall {100 * client.stall_fraction:.1f}%", flush=True)


if __name__ == "__main__":
    main()
