"""quarry's Python client: train a PyTorch model on a quarry run's mined tuples.

A `quarry launch` of a spec with `[trainer] kind = "python"` starts your script once per rank,
with the run's environment set (as `torchrun` sets its own). In the script::

    import quarry
    client = quarry.attach()                  # run id, rank, world size from the environment
    start = quarry.load_checkpoint(client)    # None, or what you saved (when resuming)
    for step in client:                       # this rank's steps: s mod world_size == rank
        x = step.images                       # torch.uint8 (B, H, W, 3): the shared memory itself
        desc = model(prepare(x))              # (B, D) descriptors, L2-normalised
        a, p, n, o, dist = step.split(desc)   # anchors, positives, negatives, other, metres
        loss = quarry.losses.volume(a, p, n, form="log")
        ...                                   # backward, optimizer step (DDP syncs gradients)
        client.publish(step.ids, desc, step.number)   # fresh embeddings for the miners
        client.report(step.number, loss=loss.item())  # progress line and metrics
        if client.checkpoint_due(step.number):
            quarry.save_checkpoint(client, {"model": model.state_dict()})

The borrowing rule: a step's pixels are the decoder's shared-memory sample, lent to you. It goes
back to the decoder when the step object and every tensor viewing its pixels are gone, or at
`step.release()` once no tensor views them. At most four steps may be held at once, so copy
what you keep (`.float()`, `.to(device)` make copies) and let steps go. The pixels are
read-only: writing into `step.images` in place is an error (copy first).
"""
import json
import os
import shutil
import sys
import warnings

import torch
import torch.distributed as dist

from . import losses
from ._native import LAYOUT_VERSION, Client as _NativeClient

__all__ = ["attach", "Client", "Step", "losses", "save_checkpoint", "load_checkpoint", "LAYOUT_VERSION"]

# torch.frombuffer warns about every read-only buffer; these pixels are read-only by design.
warnings.filterwarnings("ignore", message="The given buffer is not writable", category=UserWarning)

#: Roles of a step's images (Step.roles).
ANCHOR, POSITIVE, NEGATIVE, OTHER = 0, 1, 2, 3


def _native_attr(name, doc):
    """A read-only property passing the native object's attribute `name` through."""
    return property(lambda self: getattr(self._native, name), doc=doc)


class Step:
    """One training step of this rank: its images, their ids, roles and positions."""

    def __init__(self, native):
        self._native = native
        self._images = None

    number = _native_attr("step", "The step's number in the run (its global step).")
    n_tuples = _native_attr("n_tuples", "Tuples in the step.")
    images_per_tuple = _native_attr("images_per_tuple", "Images per tuple (anchor, positives, negatives, other).")
    address = _native_attr("address", "Address of the first pixel in shared memory (`images.data_ptr()` equals it).")

    @property
    def images(self):
        """torch.uint8 tensor (B, H, W, 3), HWC RGB: a view of the shared-memory sample, no copy."""
        if self._images is None:
            n = self._native
            if not n.held:
                raise BufferError(f"step {n.step} was released: its pixels went back to the decoder")
            flat = torch.frombuffer(n, dtype=torch.uint8)
            self._images = flat.view(len(n.ids), n.height, n.width, 3)
        return self._images

    def _tensor(name, dtype, doc):
        return property(lambda self: torch.tensor(getattr(self._native, name), dtype=dtype), doc=doc)

    ids = _tensor("ids", torch.int64, "torch.int64 (B,): the images' ids in the store.")
    roles = _tensor("roles", torch.uint8, "torch.uint8 (B,): ANCHOR, POSITIVE, NEGATIVE or OTHER per image.")
    missing = _tensor("missing", torch.bool, "torch.bool (B,): images whose record was corrupt (zero pixels).")
    positions = _tensor("positions", torch.float64, "torch.float64 (B, 3): easting, northing (m), yaw (rad).")
    conditions = _tensor("conditions", torch.uint8, "torch.uint8 (B,): the store's condition index of each image.")
    del _tensor

    def split(self, desc):
        """Splits per-image rows (B, D), in batch order, into the losses' tuple tensors:
        a (T, D), p (T, P, D), n (T, N, D), o (T, D) or None, dist (T, P) metres."""
        n = self._native
        t, k = n.n_tuples, n.images_per_tuple
        if desc.shape[0] != t * k:
            raise ValueError(f"{desc.shape[0]} rows for {t} tuples of {k} images")
        rows = desc.reshape(t, k, *desc.shape[1:])
        roles = n.roles[:k]
        pos = [i for i, r in enumerate(roles) if r == POSITIVE]
        neg = [i for i, r in enumerate(roles) if r == NEGATIVE]
        oth = [i for i, r in enumerate(roles) if r == OTHER]
        dist = torch.tensor(n.dist_m, dtype=desc.dtype, device=desc.device).reshape(t, k)[:, pos]
        o = rows[:, oth[0]] if oth else None
        return rows[:, 0], rows[:, pos], rows[:, neg], o, dist

    def release(self):
        """Gives the sample back to its decoder now, if no tensor views its pixels any more
        (True); while one does, nothing changes (False) and the sample goes back when the step
        and those tensors are gone. Afterwards `images` is an error; ids, roles and the rest stay."""
        self._images = None
        # Every tensor made from the pixels holds a reference to the native step (torch keeps
        # the buffer's owner alive): beyond ours and getrefcount's own, a view is alive.
        if sys.getrefcount(self._native) > 2:
            return False
        self._native.release()
        return True

    def __repr__(self):
        n = self._native
        return f"<quarry.Step {n.step}: {n.n_tuples} tuples of {n.images_per_tuple} images, {n.width}x{n.height}>"


class Client:
    """One rank's connection to its run (`quarry.attach()` makes it)."""

    def __init__(self, env=None):
        env = dict(os.environ if env is None else env)
        self._native = _NativeClient(env)
        self._env = env
        self._projection = {}

    rank = _native_attr("rank", "This rank.")
    world_size = _native_attr("world_size", "Ranks of the run (all hosts).")
    steps = _native_attr("steps", "Steps of the run, all ranks together.")
    cache_dim = _native_attr("cache_dim", "The feature cache's dimension.")
    stall_fraction = _native_attr("stall_fraction", "Fraction of the time since the first batch this rank waited for input.")

    @property
    def resuming(self):
        """Whether the launcher resumed the run from a checkpoint."""
        return self._env.get("QUARRY_RESUME") == "1"

    @property
    def checkpoint_dir(self):
        return self._env.get("QUARRY_CHECKPOINT_DIR")

    @property
    def spec(self):
        """The launch spec (a dict, from its TOML): your script's settings may live there."""
        import tomllib

        with open(self._env["QUARRY_SPEC"], "rb") as f:
            return tomllib.load(f)

    def __iter__(self):
        while True:
            step = self._native.next_step()
            if step is None:
                return
            # Only the wrapper refers to the native step (see Step.release).
            wrapped, step = Step(step), None
            yield wrapped

    def projection(self, dim, device="cpu"):
        """The run's (dim, cache_dim) random orthogonal projection (the tch trainer's)."""
        key = (dim, str(device))
        if key not in self._projection:
            raw = bytearray(self._native.projection(dim))
            m = torch.frombuffer(raw, dtype=torch.float32).view(dim, self.cache_dim)
            self._projection[key] = m.to(device)
        return self._projection[key]

    def publish(self, ids, desc, step=None, gather=None):
        """Sends embeddings of `ids` computed at `step` to this host's feature cache: `desc`
        (B, D) is projected to the cache's d and L2-normalised first, as the tch trainer does.
        The rows are stamped with the run's clock: `step` defaults to the step this rank read
        last, and a step the run has not reached yet is refused (ValueError).

        With several hosts every host's cache should see every rank's rows, so by default
        (`gather=None`: when torch.distributed is initialised and the run spans hosts) the rows
        are all-gathered over the ranks' process group and local rank 0 also publishes the other
        hosts' rows. That makes publish a collective: every rank calls it every step."""
        with torch.no_grad():
            d = desc.detach()
            e = d.float() @ self.projection(d.shape[1], d.device)
            e = torch.nn.functional.normalize(e, dim=1)
            rows = e.cpu().contiguous().numpy().tobytes()
        ids = ids.tolist() if hasattr(ids, "tolist") else list(ids)
        if step is None:
            step = self._native.current_step
        sent = self._native.publish_rows(ids, rows, step)
        nodes = int(self._env.get("QUARRY_NODES", "1"))
        if gather is None:
            gather = nodes > 1 and dist.is_available() and dist.is_initialized()
        if gather:
            everyone = [None] * dist.get_world_size()
            dist.all_gather_object(everyone, (self.rank, ids, rows, step))
            per_node = self.world_size // nodes
            if int(self._env.get("LOCAL_RANK", "0")) == 0:
                for rank, other_ids, other_rows, other_step in everyone:
                    if rank // per_node != self.rank // per_node:
                        sent += self._native.publish_rows(other_ids, other_rows, other_step)
        return sent

    def report(self, step, loss=None):
        """Marks `step` trained, with its loss, for the launcher's progress and metrics."""
        self._native.report(step, None if loss is None else float(loss))

    def checkpoint_due(self, step):
        """Whether this rank's `step` is the last of a checkpoint period (rank 0 writes them)."""
        every = int(self._env.get("QUARRY_CHECKPOINT_EVERY", "0") or 0)
        w = self.world_size
        # The global step count after this iteration of all ranks.
        done = step - self.rank + w
        return every > 0 and (done // every > (done - w) // every or done >= self.steps)

    def state_dict(self):
        """The data position (StatefulDataLoader style): save it with the model."""
        return dict(self._native.state_dict())

    def load_state_dict(self, state):
        """Restores a saved position; call before reading the first step."""
        self._native.load_state_dict({k: int(v) for k, v in state.items() if k in ("step", "batch", "batch_first_step")})


def attach():
    """This rank's client, from the environment the launcher set."""
    return Client()


def _fsync_dir(path):
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(client, objects, keep=3):
    """Rank 0 writes `objects` (torch.save) and the client's position as a checkpoint the
    launcher's `--resume` reads: `<checkpoint dir>/step-<N>/{state.json, torch.pt}`, written to
    a temporary directory, fsynced, renamed, then `latest` names it. Other ranks return None
    (DDP keeps their parameters equal). Keeps `keep` checkpoints, never removing `latest`'s."""
    if client.rank != 0:
        return None
    root = client.checkpoint_dir
    if not root:
        raise RuntimeError("QUARRY_CHECKPOINT_DIR is not set: run under `quarry launch`")
    os.makedirs(root, exist_ok=True)
    state = client.state_dict()
    name = f"step-{state['step']:08}"
    tmp = os.path.join(root, name + ".tmp")
    if os.path.isdir(tmp):
        shutil.rmtree(tmp)
    os.makedirs(tmp)
    torch.save(objects, os.path.join(tmp, "torch.pt"))
    with open(os.path.join(tmp, "state.json"), "w") as f:
        json.dump(state, f)
    for fname in ("torch.pt", "state.json"):
        fd = os.open(os.path.join(tmp, fname), os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    _fsync_dir(tmp)
    final = os.path.join(root, name)
    if os.path.isdir(final):
        shutil.rmtree(final)
    os.rename(tmp, final)
    latest_tmp = os.path.join(root, "latest.tmp")
    with open(latest_tmp, "w") as f:
        f.write(name)
        f.flush()
        os.fsync(f.fileno())
    os.rename(latest_tmp, os.path.join(root, "latest"))
    _fsync_dir(root)
    others = sorted(
        (os.path.getmtime(os.path.join(root, n)), n)
        for n in os.listdir(root)
        if n.startswith("step-") and not n.endswith(".tmp") and n != name
    )
    for _, n in others[: max(0, len(others) - (keep - 1))]:
        shutil.rmtree(os.path.join(root, n), ignore_errors=True)
    return final


def load_checkpoint(client, map_location="cpu"):
    """When the launcher resumed the run: the objects of the latest checkpoint, with the
    client's position restored from it. Otherwise None."""
    if not client.resuming:
        return None
    root = client.checkpoint_dir
    with open(os.path.join(root, "latest")) as f:
        name = f.read().strip()
    path = os.path.join(root, name)
    with open(os.path.join(path, "state.json")) as f:
        state = json.load(f)
    client.load_state_dict(state)
    return torch.load(os.path.join(path, "torch.pt"), map_location=map_location, weights_only=False)
