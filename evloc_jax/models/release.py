"""Read (and write) the release's PyTorch checkpoints without torch.

``load(path) -> (model, variables)`` reads a ``torch.save`` zip archive (``<name>/data.pkl`` +
``<name>/data/<key>`` raw storages) with a restricted unpickler: only an OrderedDict, the two
tensor rebuild functions and the storage type names are resolved; any other global (os.system,
builtins.eval, ...) is refused with a ValueError naming it, so a malicious file cannot run code.
Tensors are rebuilt as numpy arrays with bounds-checked strides.

Mapping (1:1 by name, see ``torch_key``): ``a.layer2.0.conv1.weight`` <-> params
``a/layer2_0/conv1/kernel``; conv weights OIHW <-> HWIO, linear weights (out, in) <-> (in, out);
batch-norm ``weight``/``bias`` -> ``scale``/``bias``, ``running_mean``/``running_var`` ->
``batch_stats`` ``mean``/``var``; ``num_batches_tracked`` is ignored (written as 0); the
release's second copy of each shortcut norm, ``downsample.1``, must equal ``norm3``.
"""

from __future__ import annotations

import collections
import os
import pickle
import re
import secrets
import struct
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from evloc_jax.models.config import RAFTConfig

# storage type names of torch (legacy typed storages, as torch.save still writes them)
_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16,
    "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}
try:  # bfloat16 comes with jax's ml_dtypes
    import ml_dtypes

    _STORAGE_DTYPES["BFloat16Storage"] = ml_dtypes.bfloat16
except ImportError:  # pragma: no cover
    pass
_DTYPE_STORAGE = {np.dtype(v).str: k for k, v in _STORAGE_DTYPES.items()}


class _StorageType:
    def __init__(self, name: str):
        self.name = name
        self.dtype = np.dtype(_STORAGE_DTYPES[name])


def _rebuild_tensor_v2(storage, offset, size, stride, requires_grad=False, hooks=None,
                       metadata=None):
    del requires_grad, hooks, metadata
    if not isinstance(storage, np.ndarray):
        raise ValueError("corrupt checkpoint: a tensor does not refer to a storage")
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or min(size + stride + (int(offset),), default=0) < 0:
        raise ValueError(f"corrupt checkpoint: bad tensor size {size} / stride {stride}")
    n = int(np.prod(size))
    if n == 0:
        return np.zeros(size, storage.dtype)
    last = int(offset) + sum((s - 1) * st for s, st in zip(size, stride))
    if last >= storage.size:
        raise ValueError(f"corrupt checkpoint: tensor {size} at offset {offset} overruns its "
                         f"storage of {storage.size} elements")
    item = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage[int(offset):], shape=size, strides=tuple(st * item for st in stride),
        writeable=False)
    return np.array(view)  # contiguous copy


def _rebuild_parameter(data, requires_grad=False, hooks=None, *args):
    del requires_grad, hooks, args
    return data


_ALLOWED = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
}


class RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only the globals a state_dict needs; storages come from the zip."""

    def __init__(self, file, zf: zipfile.ZipFile, prefix: str, byteorder: str, source: str):
        super().__init__(file)
        self._zf, self._prefix, self._byteorder, self._source = zf, prefix, byteorder, source
        self._storages: dict[str, np.ndarray] = {}

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise ValueError(
            f"{self._source}: refusing to load global '{module}.{name}': a weights file only "
            f"needs tensors and dicts (the file may be malicious or not a state_dict)")

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType)):
            raise ValueError(f"{self._source}: unsupported persistent id {pid!r:.80}")
        _, stype, key, _location, numel = pid
        key = str(key)
        if key not in self._storages:
            member = f"{self._prefix}/data/{key}"
            try:
                raw = self._zf.read(member)
            except KeyError:
                raise ValueError(f"{self._source}: storage {member} is missing (truncated file?)") from None
            dtype = stype.dtype.newbyteorder("<" if self._byteorder == "little" else ">")
            if len(raw) < int(numel) * dtype.itemsize:
                raise ValueError(f"{self._source}: storage {member} has {len(raw)} bytes, "
                                 f"expected {int(numel) * dtype.itemsize}")
            arr = np.frombuffer(raw, dtype=dtype, count=int(numel))
            self._storages[key] = arr.astype(dtype.newbyteorder("="), copy=False)
        return self._storages[key]


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a torch.save zip archive into {key: numpy array} (no code runs, no torch needed).

    Unwraps {'state_dict': ...} / {'model': ...} style checkpoints and strips 'module.' prefixes.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        with zipfile.ZipFile(path) as zf:
            pkls = [n for n in zf.namelist() if n.endswith("/data.pkl") and n.count("/") == 1]
            if not pkls:
                raise ValueError(f"{path}: no <name>/data.pkl inside: not a torch.save zip archive")
            prefix = pkls[0][: -len("/data.pkl")]
            names = set(zf.namelist())
            order = f"{prefix}/byteorder"
            byteorder = zf.read(order).decode().strip() if order in names else "little"
            with zf.open(pkls[0]) as fh:
                obj = RestrictedUnpickler(fh, zf, prefix, byteorder, str(path)).load()
    except zipfile.BadZipFile as e:
        raise ValueError(f"{path}: not a complete zip archive ({e}); the file is truncated or "
                         f"corrupt, or a legacy (pre-1.6) torch file: re-save it with torch.save") from None
    except (EOFError, pickle.UnpicklingError, TypeError, KeyError, IndexError, AttributeError,
            struct.error) as e:
        raise ValueError(f"{path}: corrupt data.pkl ({type(e).__name__}: {e})") from None
    return _unwrap(obj, path)


def _unwrap(obj: Any, path) -> dict[str, np.ndarray]:
    def is_sd(d):
        return isinstance(d, Mapping) and d and all(isinstance(v, np.ndarray) for v in d.values())

    if isinstance(obj, Mapping) and not is_sd(obj):
        for key in ("state_dict", "model_state_dict", "model", "net", "params"):
            if is_sd(obj.get(key)):
                obj = obj[key]
                break
    if not is_sd(obj):
        raise ValueError(f"{path}: no state_dict of tensors found (top-level keys: "
                         f"{list(obj)[:8] if isinstance(obj, Mapping) else type(obj).__name__})")
    out = {}
    for k, v in obj.items():
        k = str(k)
        while k.startswith("module."):
            k = k[len("module."):]
        out[k] = v
    return out


# ----------------------------------------------------------------------------- name mapping
_NUM = re.compile(r"^(.*)_(\d+)$")
_LEAF = {("params", "kernel"): "weight", ("params", "bias"): "bias", ("params", "scale"): "weight",
         ("batch_stats", "mean"): "running_mean", ("batch_stats", "var"): "running_var"}


def torch_key(collection: str, path: tuple[str, ...]) -> str:
    """Flax variable ('params', ('cnet', 'layer2_0', 'downsample_0', 'kernel')) -> torch key
    'cnet.layer2.0.downsample.0.weight'."""
    parts = []
    for p in path[:-1]:
        m = _NUM.match(p)
        parts.extend([m.group(1), m.group(2)] if m else [p])
    return ".".join(parts + [_LEAF[(collection, path[-1])]])


def to_torch_layout(x: np.ndarray) -> np.ndarray:
    """HWIO conv kernel -> OIHW; (in, out) linear kernel -> (out, in); vectors unchanged."""
    if x.ndim == 4:
        return np.transpose(x, (3, 2, 0, 1))
    if x.ndim == 2:
        return x.T
    return x


def from_torch_layout(x: np.ndarray) -> np.ndarray:
    if x.ndim == 4:
        return np.transpose(x, (2, 3, 1, 0))
    if x.ndim == 2:
        return x.T
    return x


def _expected(config: RAFTConfig):
    """[(collection, path, torch_key, flax shape)] for a config, without allocating."""
    import jax

    from evloc_jax.models.raft import EventDepthRAFT, variable_shapes

    model = EventDepthRAFT(config)
    shapes = variable_shapes(model)
    out = []
    for coll in ("params", "batch_stats"):
        flat = jax.tree_util.tree_flatten_with_path(shapes.get(coll, {}))[0]
        for kp, leaf in flat:
            path = tuple(k.key for k in kp)
            out.append((coll, path, torch_key(coll, path), tuple(leaf.shape)))
    return model, out


def _torch_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    if len(shape) == 4:
        return (shape[3], shape[2], shape[0], shape[1])
    if len(shape) == 2:
        return (shape[1], shape[0])
    return shape


def infer_config(sd: Mapping[str, np.ndarray], image_size=None, **overrides) -> RAFTConfig:
    """Read event channels, dims, corr levels and OAM presence / image size from a state_dict."""
    def shape(k):
        if k not in sd:
            raise ValueError(f"state_dict has no key '{k}': not an event-depth RAFT checkpoint")
        return tuple(sd[k].shape)

    hidden = shape("update_block.gru.convz1.weight")[0]
    corr_ch = shape("update_block.encoder.convc1.weight")[1]
    radius = overrides.pop("corr_radius", 4)
    levels, rem = divmod(corr_ch, (2 * radius + 1) ** 2)
    if rem or levels < 1:
        raise ValueError(f"update_block.encoder.convc1.weight has {corr_ch} input channels: not "
                         f"levels * (2*{radius}+1)^2")
    kw = dict(event_channels=shape("fnet_event.conv1.weight")[1],
              feature_dim=shape("fnet_event.conv2.weight")[0], hidden_dim=hidden,
              context_dim=shape("cnet.conv2.weight")[0] - hidden, corr_levels=levels,
              corr_radius=radius, oam="offset_head.fc1.weight" in sd,
              context_norm="batch" if "cnet.norm1.weight" in sd else "instance",
              encoder_widths=(shape("fnet_event.conv1.weight")[0],
                              shape("fnet_event.layer2.0.conv1.weight")[0],
                              shape("fnet_event.layer3.0.conv1.weight")[0]))
    if kw["oam"]:
        from evloc_jax.models.oam import oam_fc_inputs

        fc_in = shape("offset_head.fc1.weight")[1]
        if image_size is None:
            if fc_in != oam_fc_inputs(600, 960):
                raise ValueError(f"offset_head.fc1.weight has {fc_in} inputs, not the 600 x 960 "
                                 f"one ({oam_fc_inputs(600, 960)}): pass image_size=(H, W)")
            image_size = (600, 960)
        kw["image_size"] = tuple(image_size)
    kw.update(overrides)
    return RAFTConfig(**kw)


def state_dict_to_variables(sd: Mapping[str, np.ndarray], config: RAFTConfig,
                            source: str = "state_dict"):
    """Map a torch state_dict onto EventDepthRAFT(config) variables; strict on keys and shapes."""
    import jax.numpy as jnp

    model, expected = _expected(config)
    seen = set()
    variables: dict = {"params": {}, "batch_stats": {}}
    for coll, path, key, shape in expected:
        if key not in sd:
            raise ValueError(f"{source}: key '{key}' expected by {config} is missing")
        got = tuple(sd[key].shape)
        if got != _torch_shape(shape):
            raise ValueError(f"{source}: key '{key}' has shape {got}, the model expects "
                             f"{_torch_shape(shape)}")
        node = variables[coll]
        for p in path[:-1]:
            node = node.setdefault(p, {})
        node[path[-1]] = jnp.asarray(from_torch_layout(np.asarray(sd[key], np.float32)))
        seen.add(key)
        twin = key.replace(".norm3.", ".downsample.1.")
        if twin != key:
            if twin not in sd or not np.array_equal(sd[twin], sd[key]):
                raise ValueError(f"{source}: '{twin}' is missing or differs from '{key}'")
            seen.add(twin)
    for key in sd:
        if key in seen or key.endswith("num_batches_tracked"):
            continue
        raise ValueError(f"{source}: unexpected key '{key}' {tuple(sd[key].shape)} for {config}")
    if not variables["batch_stats"]:
        del variables["batch_stats"]
    return model, variables


def load(path: str | os.PathLike, config: RAFTConfig | None = None, *, image_size=None):
    """Load a release .pth -> (EventDepthRAFT, {'params', 'batch_stats'}).

    The config is inferred from the state_dict unless given (then keys and shapes must match it).
    An OAM checkpoint for another input size than 600 x 960 needs ``image_size=(H, W)``.
    """
    sd = read_state_dict(path)
    if config is None:
        config = infer_config(sd, image_size=image_size)
    return state_dict_to_variables(sd, config, source=str(path))


# ----------------------------------------------------------------------------- writer
class _PickleWriter:
    """Minimal protocol-2 pickle writer for a torch state_dict (OrderedDict of tensors)."""

    def __init__(self):
        self.buf = bytearray(b"\x80\x02")

    def global_(self, module: str, name: str):
        self.buf += b"c" + f"{module}\n{name}\n".encode()

    def str_(self, s: str):
        b = s.encode("utf-8")
        self.buf += b"X" + struct.pack("<I", len(b)) + b

    def int_(self, v: int):
        if 0 <= v < 256:
            self.buf += b"K" + bytes([v])
        elif 0 <= v < 65536:
            self.buf += b"M" + struct.pack("<H", v)
        elif -(2**31) <= v < 2**31:
            self.buf += b"J" + struct.pack("<i", v)
        else:
            raw = v.to_bytes((v.bit_length() + 8) // 8, "little", signed=True)
            self.buf += b"\x8a" + bytes([len(raw)]) + raw

    def tuple_(self, items):
        self.buf += b"("
        for it in items:
            self.int_(it) if isinstance(it, int) else self.str_(it)
        self.buf += b"t"

    def tensor(self, key: str, storage_name: str, shape, numel: int):
        self.global_("torch._utils", "_rebuild_tensor_v2")
        self.buf += b"(("  # args tuple, persistent id tuple
        self.str_("storage")
        self.global_("torch", storage_name)
        self.str_(key)
        self.str_("cpu")
        self.int_(numel)
        self.buf += b"tQ"  # TUPLE, BINPERSID
        self.int_(0)
        self.tuple_(shape)
        strides, acc = [], 1
        for s in reversed(shape):
            strides.insert(0, acc)
            acc *= max(s, 1)
        self.tuple_(strides)
        self.buf += b"\x89"  # requires_grad False
        self.global_("collections", "OrderedDict")
        self.buf += b")R"  # backward hooks = OrderedDict()
        self.buf += b"tR"


def write_state_dict(path: str | os.PathLike, sd: Mapping[str, np.ndarray],
                     archive: str = "archive") -> None:
    """Write {key: array} as a torch.save-style zip (stored, 64-byte aligned data); atomic."""
    path = Path(path)
    w = _PickleWriter()
    w.global_("collections", "OrderedDict")
    w.buf += b")R("  # OrderedDict(), MARK for SETITEMS
    blobs = []
    for i, (key, arr) in enumerate(sd.items()):
        arr = np.ascontiguousarray(arr)
        arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
        storage = _DTYPE_STORAGE.get(arr.dtype.newbyteorder("=").str)
        if storage is None:
            raise ValueError(f"cannot export '{key}' of dtype {arr.dtype}")
        w.str_(key)
        w.tensor(str(i), storage, tuple(int(s) for s in arr.shape), int(arr.size))
        blobs.append((str(i), arr.tobytes()))
    w.buf += b"u."  # SETITEMS, STOP
    # a new file of a unique hidden name, made by open() so that it has the umask's mode (0644
    # by default; mkstemp would give 0600), then renamed: atomic, and nothing left on an error
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED) as zf:
            def put(name, data):
                info = zipfile.ZipInfo(f"{archive}/{name}", date_time=(1980, 1, 1, 0, 0, 0))
                start = zf.fp.tell() + 30 + len(info.filename.encode())
                pad = (-(start + 4)) % 64
                info.extra = b"FB" + struct.pack("<H", pad) + b"Z" * pad  # torch's alignment
                zf.writestr(info, data)

            put("data.pkl", bytes(w.buf))
            put("byteorder", b"little")
            for name, data in blobs:
                put(f"data/{name}", data)
            put("version", b"3\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def variables_to_state_dict(variables: Mapping, config: RAFTConfig) -> dict[str, np.ndarray]:
    """Flax variables -> torch state_dict (with the release's duplicate ``downsample.1`` keys)."""
    _, expected = _expected(config)
    sd: dict[str, np.ndarray] = {}
    for coll, path, key, _shape in expected:
        node = variables[coll]
        for p in path:
            node = node[p]
        arr = to_torch_layout(np.asarray(node, np.float32))
        sd[key] = arr
        twin = key.replace(".norm3.", ".downsample.1.")
        if twin != key:
            sd[twin] = arr
        if coll == "batch_stats" and path[-1] == "var":
            sd[key[: -len("running_var")] + "num_batches_tracked"] = np.zeros((), np.int64)
    return sd


def export(path: str | os.PathLike, variables: Mapping, config: RAFTConfig) -> None:
    """Write variables of EventDepthRAFT(config) as a release-style .pth (torch.load-able layout)."""
    write_state_dict(path, variables_to_state_dict(variables, config))
