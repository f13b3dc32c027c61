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
read-only: writing into `step.images` or a view of it in place (`images.div_(255)`,
`images[0] = 0`) raises a RuntimeError (copy first: `images.float().div_(255)`).
"""
import datetime
import json
import os
import shutil
import sys
import threading
import time
import warnings

import torch
import torch.distributed as dist

from . import losses
from ._native import EXIT_HOST_LOST, LAYOUT_VERSION, Client as _NativeClient

__all__ = [
    "attach",
    "Client",
    "Step",
    "ReadOnlyPixels",
    "losses",
    "save_checkpoint",
    "load_checkpoint",
    "LAYOUT_VERSION",
    "EXIT_HOST_LOST",
]

# In-place dunders: `images += 1` and the like write into their left operand.
_IN_PLACE_DUNDERS = frozenset(
    f"__i{op}__" for op in ("add", "sub", "mul", "truediv", "floordiv", "mod", "pow", "matmul", "and", "or", "xor", "lshift", "rshift")
) | {"__setitem__"}


def _storage(t):
    """The address of a tensor's storage (None where it has none: sparse, meta)."""
    try:
        return t.untyped_storage().data_ptr()
    except (RuntimeError, NotImplementedError):
        return None


class ReadOnlyPixels(torch.Tensor):
    """A step's pixels and every view of them (`images[0]`, `.permute(...)`, `.flatten()`): the
    decoder's read-only shared memory, so an in-place operation on one (`div_`, `+=`,
    `x[...] = v`, `out=`) raises a RuntimeError instead of faulting or corrupting the sample,
    and `.numpy()` gives a read-only array. Operations that make new tensors (`.float()`,
    `.to(device)`, `.clone()`) give ordinary tensors, free to write."""

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        ours = {p for a in args if isinstance(a, ReadOnlyPixels) and (p := _storage(a)) is not None}
        name = getattr(func, "__name__", "")
        first = args[0] if args else None
        writes = isinstance(first, ReadOnlyPixels) and (
            name in _IN_PLACE_DUNDERS or (name.endswith("_") and not name.startswith("__") and name != "requires_grad_")
        )
        out = kwargs.get("out")
        outs = out if isinstance(out, (tuple, list)) else (out,)
        if writes or any(isinstance(o, ReadOnlyPixels) for o in outs):
            raise RuntimeError(
                f"step.images is the decoder's read-only shared memory: `{name or func}` would write into it; "
                "copy first (`images.float()`, `images.clone()`, `images.to(device)`)"
            )
        with torch._C.DisableTorchFunctionSubclass():
            result = func(*args, **kwargs)
        return _protect(result, ours)


def _protect(result, ours):
    """`result` with every tensor that views the pixels (same storage) kept read-only, and
    every numpy array made from them marked read-only."""
    if isinstance(result, torch.Tensor):
        if not isinstance(result, ReadOnlyPixels) and _storage(result) in ours:
            return result.as_subclass(ReadOnlyPixels)
        return result
    if isinstance(result, (tuple, list)):
        return type(result)(_protect(r, ours) for r in result)
    if type(result).__module__ == "numpy" and hasattr(result, "flags"):
        result.flags.writeable = False
    return result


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
        """torch.uint8 tensor (B, H, W, 3), HWC RGB: a view of the shared-memory sample, no copy,
        read-only (a `ReadOnlyPixels`: an in-place operation on it is an error)."""
        if self._images is None:
            n = self._native
            if not n.held:
                raise BufferError(f"step {n.step} was released: its pixels went back to the decoder")
            # Each tensor holds a lease of its own on the sample, counted by the native step
            # until the tensor's storage is gone (so release() cannot free what it views).
            # torch.frombuffer warns that the buffer is read-only: ReadOnlyPixels is the answer.
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message="The given buffer is not writable", category=UserWarning)
                flat = torch.frombuffer(n.lease(), dtype=torch.uint8)
            self._images = flat.as_subclass(ReadOnlyPixels).view(len(n.ids), n.height, n.width, 3)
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
        # The native step counts the pixels' live leases (one per tensor storage) and refuses.
        try:
            self._native.release()
        except BufferError:
            return False
        return True

    def __repr__(self):
        n = self._native
        return f"<quarry.Step {n.step}: {n.n_tuples} tuples of {n.images_per_tuple} images, {n.width}x{n.height}>"


class _HostWatch(threading.Thread):
    """Watches the run's other hosts through the ranks' rendezvous store (a TCPStore client of
    its own at MASTER_ADDR:MASTER_PORT): each rank sets a beat counter every second and reads
    the other hosts' ranks'. A host whose ranks stop beating for `timeout_s` (killed, frozen, cut
    off), or a rendezvous that cannot be reached for as long, ends this rank with one clear
    message and EXIT_HOST_LOST, instead of a wait in the next collective until the backend's
    own timeout. A rank that finished says so (`done`) and is not watched any more."""

    def __init__(self, client, timeout_s):
        super().__init__(name="quarry-host-watch", daemon=True)
        env = client._env
        self.rank, self.timeout = client.rank, timeout_s
        self.interval = min(1.0, timeout_s / 4)
        per_node = client.world_size // int(env.get("QUARRY_NODES", "1"))
        self.host_of = lambda r: r // per_node
        self.others = [r for r in range(client.world_size) if self.host_of(r) != self.host_of(self.rank)]
        self.master = (env.get("MASTER_ADDR", "127.0.0.1"), int(env.get("MASTER_PORT", "0")))
        self.finished = threading.Event()
        self.store = None

    def _connect(self):
        addr, port = self.master
        return dist.TCPStore(
            addr, port, is_master=False, wait_for_workers=False, timeout=datetime.timedelta(seconds=max(1.0, self.interval))
        )

    def run(self):
        now = time.monotonic()
        seen = {r: (None, now) for r in self.others}
        beats, reached = 0, now
        while not self.finished.wait(self.interval):
            now = time.monotonic()
            try:
                if self.store is None:
                    self.store = self._connect()
                beats += 1
                self.store.set(f"quarry/alive/{self.rank}", str(beats))
                for r in list(seen):
                    if self.store.check([f"quarry/done/{r}"]):
                        del seen[r]
                    elif self.store.check([f"quarry/alive/{r}"]):
                        v = self.store.get(f"quarry/alive/{r}")
                        if v != seen[r][0]:
                            seen[r] = (v, now)
                reached = now
            except Exception as e:  # the store's errors are RuntimeError subclasses, or OSError
                self.store = None
                if 0 not in seen:
                    return  # rank 0 (the rendezvous) finished: nothing left to watch by
                if now - reached > self.timeout:
                    addr, port = self.master
                    self._lost(
                        f"host {self.host_of(0)} lost: the ranks' rendezvous at {addr}:{port} could not be reached "
                        f"for {now - reached:.0f} s ({type(e).__name__}: {e})"
                    )
                continue
            for r, (_, t) in seen.items():
                if now - t > self.timeout:
                    self._lost(f"host {self.host_of(r)} lost: rank {r} showed no sign of life for {now - t:.0f} s")

    def _lost(self, why):
        # The launcher adds what to do next and the checkpoint to resume from.
        print(f"quarry: rank {self.rank}: {why}", file=sys.stderr, flush=True)
        sys.stdout.flush()
        # The main thread may be blocked in a collective that would wait for the lost host.
        os._exit(EXIT_HOST_LOST)

    def diagnose(self):
        """Why a collective failed, when it is a lost host: another host's rank whose beat does
        not move for a few beats, or a rendezvous that cannot be reached. None otherwise."""
        try:
            store = self._connect()
            keys = {r: f"quarry/alive/{r}" for r in self.others if not store.check([f"quarry/done/{r}"])}
            before = {r: store.get(k) if store.check([k]) else None for r, k in keys.items()}
            time.sleep(3 * self.interval)
            for r, k in keys.items():
                if (store.get(k) if store.check([k]) else None) == before[r]:
                    return f"host {self.host_of(r)} lost: rank {r} showed no sign of life for {3 * self.interval:.0f} s"
        except Exception as e:
            addr, port = self.master
            return f"host {self.host_of(0)} lost: the ranks' rendezvous at {addr}:{port} cannot be reached ({type(e).__name__})"
        return None

    def finish(self):
        """This rank trained its last step: tell the others, stop watching."""
        self.finished.set()
        try:
            (self.store or self._connect()).set(f"quarry/done/{self.rank}", "1")
        except Exception:
            pass  # the rendezvous is gone with rank 0, which has finished too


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
        watch = self._watch_hosts()
        while True:
            step = self._native.next_step()
            if step is None:
                if watch is not None:
                    watch.finish()
                return
            # Only the wrapper refers to the native step (see Step.release).
            wrapped, step = Step(step), None
            yield wrapped

    def _watch_hosts(self):
        """With several hosts and torch.distributed initialised (the rendezvous store exists),
        the thread that ends this rank when another host is lost (`[trainer] host_timeout_s`)."""
        if int(self._env.get("QUARRY_NODES", "1")) < 2 or not (dist.is_available() and dist.is_initialized()):
            return None
        watch = _HostWatch(self, float(self._env.get("QUARRY_HOST_TIMEOUT_S", "60")))
        watch.start()
        # A collective usually fails at once when a peer's connection drops (gloo): say which
        # host was lost rather than leave a backend's traceback as the run's last word.
        previous = sys.excepthook

        def hook(kind, value, tb):
            why = None if watch.finished.is_set() else watch.diagnose()
            if why is not None:
                watch._lost(f"{why} (this rank's error: {kind.__name__}: {str(value).splitlines()[0] if str(value) else ''})")
            previous(kind, value, tb)

        sys.excepthook = hook
        return watch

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
