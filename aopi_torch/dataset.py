"""The demonstration set D: (observation z, action a) rows of E independent experiments.

``Dataset.data`` is a TensorDict of batch ``[E, capacity]`` with keys

- ``observation [E, capacity, obs_dim]`` float32 — the observation z (3-D for the positioning task),
- ``action [E, capacity, act_dim]`` float32 — the action a,
- ``source [E, capacity]`` int64 — a :class:`Source` (demo, correction, more_demo),
- ``run [E, capacity]`` int64 — the practice-run index that produced the row (0 for demonstrations),
- ``operator [E, capacity]`` int64 — the advice-operator that made the row (-1 = none),
- ``step [E, capacity]`` int64 — the time step of the row in its prediction trace,

and ``length [E]`` int64 counts the valid rows of each experiment; rows past ``length[e]`` are padding
(zeros) and are masked out of every fit. Appending writes into preallocated capacity, which doubles when
full, so a practice run costs O(rows added), not O(N).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from enum import IntEnum
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

__all__ = ["Dataset", "Source"]

FORMAT_NAME = "aopi-torch.dataset"
FORMAT_VERSION = 1
_MANIFEST = "manifest.json"
_DATA_DIR = "data"
_INT_KEYS = ("source", "run", "operator", "step")


class Source(IntEnum):
    """Where a row of D came from (section 3.1.2: Base, FB, M-Demo)."""

    DEMO = 0
    CORRECTION = 1
    MORE_DEMO = 2
    #: DAgger: a visited state labelled with the expert's action
    EXPERT_LABEL = 3
    #: HG-DAgger: a step of a takeover, as the teacher drove it
    TAKEOVER = 4


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class Dataset:
    """The demonstration set D of ``E`` experiments, stored as a TensorDict ``[E, capacity]``.

    Args:
        num_experiments: ``E``, the number of independent experiments (each its own D).
        capacity: rows preallocated per experiment; doubles when an append needs more.
        obs_dim: observation width (3 for the positioning task).
        act_dim: action width (2: translational and rotational speed).

    >>> ds = Dataset(2, capacity=4)
    >>> obs, act = torch.zeros(2, 3, 3), torch.ones(2, 3, 2)
    >>> mask = torch.tensor([[True, True, True], [True, False, False]])
    >>> ds.append(obs, act, mask=mask, source=Source.DEMO)
    >>> ds.length.tolist(), ds.observation.shape, ds.mask().tolist()
    ([3, 1], torch.Size([2, 3, 3]), [[True, True, True], [True, False, False]])
    """

    def __init__(
        self, num_experiments: int = 1, *, capacity: int = 1024, obs_dim: int = 3, act_dim: int = 2
    ) -> None:
        if int(num_experiments) < 1:
            raise ValueError(f"num_experiments must be >= 1, got {num_experiments}")
        if int(capacity) < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        if int(obs_dim) < 1 or int(act_dim) < 1:
            raise ValueError(f"obs_dim and act_dim must be >= 1, got {obs_dim}, {act_dim}")
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.data = self._empty(int(num_experiments), int(capacity))
        self.length = torch.zeros(int(num_experiments), dtype=torch.int64)

    # ------------------------------------------------------------------ storage
    def _empty(self, num_experiments: int, capacity: int) -> TensorDict:
        e, c = num_experiments, capacity
        fields: dict[str, torch.Tensor] = {
            "observation": torch.zeros(e, c, self.obs_dim, dtype=torch.float32),
            "action": torch.zeros(e, c, self.act_dim, dtype=torch.float32),
        }
        for key in _INT_KEYS:
            fields[key] = torch.zeros(e, c, dtype=torch.int64)
        return TensorDict(fields, batch_size=[e, c])

    @property
    def num_experiments(self) -> int:
        """``E``."""
        return int(self.data.batch_size[0])

    @property
    def capacity(self) -> int:
        """Rows allocated per experiment (``>= length.max()``)."""
        return int(self.data.batch_size[1])

    @property
    def max_length(self) -> int:
        """``L = max(length)``, the row count of :meth:`view`."""
        return int(self.length.max()) if self.length.numel() else 0

    def reserve(self, rows: int) -> None:
        """Make room for ``rows`` rows per experiment, doubling the capacity as often as needed.

        One copy of the valid prefix per doubling, so appends are amortised O(rows added).
        """
        if rows <= self.capacity:
            return
        new_capacity = self.capacity
        while new_capacity < rows:
            new_capacity *= 2
        grown = self._empty(self.num_experiments, new_capacity)
        keep = self.max_length
        grown[:, :keep] = self.data[:, :keep]
        self.data = grown

    # ------------------------------------------------------------------ writing
    def _int_field(self, name: str, value: Any, e: int, m: int) -> torch.Tensor:
        t = torch.as_tensor(value)
        if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
            raise ValueError(f"{name} must be integer, got dtype {t.dtype}")
        try:
            return t.to(torch.int64).expand(e, m)
        except RuntimeError:
            raise ValueError(
                f"{name} must be an int or broadcast to [E, M] = [{e}, {m}], got shape {tuple(t.shape)}"
            ) from None

    def append(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        *,
        mask: torch.Tensor | None = None,
        source: int | torch.Tensor,
        run: int | torch.Tensor = 0,
        operator: int | torch.Tensor = -1,
        step: int | torch.Tensor | None = None,
    ) -> None:
        """Append the masked rows of each experiment, in order, after its current length.

        Shapes: ``observation [E, M, obs_dim]``, ``action [E, M, act_dim]``, ``mask [E, M]`` bool
        (``None``: all rows); ``source``, ``run``, ``operator``, ``step`` are ints or ``[E, M]`` int
        tensors (ints broadcast). ``step=None`` stores the column index ``m`` (right when each call
        appends one trace ``[E, T]``). Vectorised over E: each row's destination is
        ``length[e] + cumsum(mask[e])[m] - 1``, then one scatter per key.

        >>> ds = Dataset(1, capacity=1)
        >>> ds.append(torch.ones(1, 5, 3), torch.ones(1, 5, 2), source=Source.CORRECTION, run=2)
        >>> ds.length.tolist(), ds.capacity, ds.data["run"][0, :5].tolist()
        ([5], 8, [2, 2, 2, 2, 2])
        """
        e = self.num_experiments
        observation = torch.as_tensor(observation)
        action = torch.as_tensor(action)
        if observation.dim() != 3 or observation.shape[0] != e or observation.shape[2] != self.obs_dim:
            raise ValueError(
                f"observation must be [E, M, {self.obs_dim}] with E={e}, got {tuple(observation.shape)}"
            )
        m = observation.shape[1]
        if tuple(action.shape) != (e, m, self.act_dim):
            raise ValueError(f"action must be [{e}, {m}, {self.act_dim}], got {tuple(action.shape)}")
        if mask is None:
            mask = torch.ones(e, m, dtype=torch.bool)
        else:
            mask = torch.as_tensor(mask)
            if mask.dtype != torch.bool or tuple(mask.shape) != (e, m):
                raise ValueError(f"mask must be bool [{e}, {m}], got {mask.dtype} {tuple(mask.shape)}")
        if step is None:
            step = torch.arange(m, dtype=torch.int64)
        ints = {
            "source": self._int_field("source", source, e, m),
            "run": self._int_field("run", run, e, m),
            "operator": self._int_field("operator", operator, e, m),
            "step": self._int_field("step", step, e, m),
        }
        sel = mask
        if not bool(torch.isin(ints["source"][sel], torch.tensor([int(s) for s in Source])).all()):
            raise ValueError(
                f"source must be one of {[int(s) for s in Source]} ({', '.join(Source.__members__)})"
            )
        if bool((ints["operator"][sel] < -1).any()):
            raise ValueError("operator must be >= -1 (-1 = none)")
        if bool((ints["run"][sel] < 0).any()):
            raise ValueError("run must be >= 0")
        obs32 = observation.to(torch.float32)
        act32 = action.to(torch.float32)
        if not bool(torch.isfinite(obs32[sel]).all() and torch.isfinite(act32[sel]).all()):
            raise ValueError("observation and action rows to append must be finite (no NaN / inf)")

        counts = mask.sum(dim=1)
        self.reserve(int((self.length + counts).max()))
        dest = self.length[:, None] + torch.cumsum(mask.to(torch.int64), dim=1) - 1  # [E, M]
        e_idx, m_idx = mask.nonzero(as_tuple=True)
        d_idx = dest[e_idx, m_idx]
        self.data["observation"][e_idx, d_idx] = obs32[e_idx, m_idx]
        self.data["action"][e_idx, d_idx] = act32[e_idx, m_idx]
        for key, value in ints.items():
            self.data[key][e_idx, d_idx] = value[e_idx, m_idx]
        self.length = self.length + counts

    # ------------------------------------------------------------------ reading
    def view(self) -> TensorDict:
        """The rows ``[E, L]`` with ``L = max(length)`` (a view; rows past ``length[e]`` are padding)."""
        return self.data[:, : self.max_length]

    def mask(self) -> torch.Tensor:
        """``[E, L]`` bool: True on the valid rows of :meth:`view`."""
        return torch.arange(self.max_length)[None, :] < self.length[:, None]

    @property
    def observation(self) -> torch.Tensor:
        """``[E, L, obs_dim]`` view of the observations (padding past ``length[e]``)."""
        return self.data["observation"][:, : self.max_length]

    @property
    def action(self) -> torch.Tensor:
        """``[E, L, act_dim]`` view of the actions (padding past ``length[e]``)."""
        return self.data["action"][:, : self.max_length]

    def counts_by_source(self) -> torch.Tensor:
        """``[E, len(Source)]`` int64: the valid rows of each experiment per :class:`Source`.

        >>> ds = Dataset.from_tensors(torch.zeros(4, 3), torch.zeros(4, 2))
        >>> ds.counts_by_source().tolist()
        [[4, 0, 0, 0, 0]]
        """
        src = self.data["source"][:, : self.max_length]
        onehot = torch.nn.functional.one_hot(src, num_classes=len(Source)) * self.mask()[..., None]
        return onehot.sum(dim=1)

    def experiment(self, e: int) -> Dataset:
        """A copy of experiment ``e`` as its own Dataset (``E = 1``)."""
        if not -self.num_experiments <= e < self.num_experiments:
            raise IndexError(f"experiment {e} out of range for E={self.num_experiments}")
        e = e % self.num_experiments
        out = Dataset(1, capacity=self.capacity, obs_dim=self.obs_dim, act_dim=self.act_dim)
        out.data = self.data[e : e + 1].clone()
        out.length = self.length[e : e + 1].clone()
        return out

    @classmethod
    def from_tensors(
        cls,
        observation: torch.Tensor,
        action: torch.Tensor,
        lengths: torch.Tensor | None = None,
        *,
        source: int | torch.Tensor = Source.DEMO,
        run: int | torch.Tensor = 0,
        operator: int | torch.Tensor = -1,
        step: int | torch.Tensor | None = None,
    ) -> Dataset:
        """Build a Dataset from ``obs [N, d], act [N, k]`` (E = 1) or ``[E, N, .]`` with ``lengths [E]``.

        >>> ds = Dataset.from_tensors(torch.zeros(2, 5, 3), torch.zeros(2, 5, 2), torch.tensor([5, 2]))
        >>> ds.length.tolist(), ds.observation.shape
        ([5, 2], torch.Size([2, 5, 3]))
        """
        observation = torch.as_tensor(observation)
        action = torch.as_tensor(action)
        if observation.dim() == 2 and action.dim() == 2:
            observation, action = observation[None], action[None]
        if observation.dim() != 3 or action.dim() != 3:
            raise ValueError(
                f"from_tensors expects [N, d] / [N, k] or [E, N, d] / [E, N, k], got "
                f"{tuple(observation.shape)} and {tuple(action.shape)}"
            )
        e, n = observation.shape[:2]
        mask = None
        if lengths is not None:
            lengths = torch.as_tensor(lengths, dtype=torch.int64).reshape(-1)
            if lengths.shape != (e,) or bool((lengths < 0).any() or (lengths > n).any()):
                raise ValueError(f"lengths must be [E={e}] with values in [0, {n}], got {lengths.tolist()}")
            mask = torch.arange(n)[None, :] < lengths[:, None]
        ds = cls(e, capacity=max(n, 1), obs_dim=observation.shape[2], act_dim=action.shape[-1])
        ds.append(observation, action, mask=mask, source=source, run=run, operator=operator, step=step)
        return ds

    def __repr__(self) -> str:
        return (
            f"Dataset(E={self.num_experiments}, capacity={self.capacity}, lengths={self.length.tolist()}, "
            f"obs_dim={self.obs_dim}, act_dim={self.act_dim})"
        )

    # ------------------------------------------------------------------ files
    def _expected_fields(self, rows: int) -> dict[str, tuple[torch.dtype, list[int]]]:
        e = self.num_experiments
        out = {
            "observation": (torch.float32, [e, rows, self.obs_dim]),
            "action": (torch.float32, [e, rows, self.act_dim]),
        }
        for key in _INT_KEYS:
            out[key] = (torch.int64, [e, rows])
        return out

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write D to the directory ``path``: a TensorDict memmap of the ``[E, L]`` prefix + manifest.json.

        The manifest records the format name and version, ``E``, the dims, the lengths, and each key's
        dtype, shape, byte count and sha256, so :meth:`load` can refuse a file that does not match.
        An existing Dataset directory is overwritten; any other non-empty directory is refused.

        >>> import tempfile
        >>> ds = Dataset.from_tensors(torch.ones(3, 3), torch.ones(3, 2))
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     ds.save(f"{tmp}/d")
        ...     Dataset.load(f"{tmp}/d").length.tolist()
        [3]
        """
        path = Path(path)
        if path.exists():
            if not path.is_dir():
                raise ValueError(f"cannot save Dataset to {path}: exists and is not a directory")
            if any(path.iterdir()) and not (path / _MANIFEST).is_file():
                raise ValueError(f"cannot save Dataset to {path}: non-empty directory without {_MANIFEST}")
            (path / _MANIFEST).unlink(missing_ok=True)  # an interrupted save leaves no valid manifest
            shutil.rmtree(path / _DATA_DIR, ignore_errors=True)
        path.mkdir(parents=True, exist_ok=True)
        rows = self.max_length
        prefix = self.data[:, :rows].contiguous()
        prefix.memmap(path / _DATA_DIR)
        keys: dict[str, Any] = {}
        for key, (dtype, shape) in self._expected_fields(rows).items():
            file = path / _DATA_DIR / f"{key}.memmap"
            nbytes = prefix[key].numel() * prefix[key].element_size()
            keys[key] = {
                "dtype": str(dtype).removeprefix("torch."),
                "shape": shape,
                "bytes": nbytes,
                "sha256": _sha256(file) if nbytes else None,
            }
        manifest = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "num_experiments": self.num_experiments,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "rows": rows,
            "lengths": self.length.tolist(),
            "keys": keys,
        }
        tmp = path / (_MANIFEST + ".tmp")
        tmp.write_text(json.dumps(manifest, indent=1))
        tmp.replace(path / _MANIFEST)  # the manifest appears only once the data is complete

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, verify: bool = True) -> Dataset:
        """Read a Dataset written by :meth:`save`; capacity is ``max(L, 1)`` (it grows on append).

        A missing or unreadable manifest, another format or version, lengths outside ``[0, L]``,
        a key, dtype or shape that does not match, a truncated file, or (``verify=True``) a sha256
        mismatch raises a one-line ``ValueError`` naming ``path`` and the problem.
        """
        path = Path(path)

        def refuse(problem: str) -> ValueError:
            return ValueError(f"cannot load Dataset from {path}: {problem}")

        manifest_file = path / _MANIFEST
        if not manifest_file.is_file():
            raise refuse(f"no {_MANIFEST} (not a saved Dataset)")
        try:
            manifest = json.loads(manifest_file.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise refuse(
                f"unreadable {_MANIFEST} ({type(err).__name__}: {str(err).splitlines()[0]})"
            ) from None
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
            got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
            raise refuse(f"format is {got!r}, expected {FORMAT_NAME!r}")
        if manifest.get("version") != FORMAT_VERSION:
            raise refuse(
                f"format version {manifest.get('version')!r} is not supported (expected {FORMAT_VERSION})"
            )
        try:
            e = int(manifest["num_experiments"])
            obs_dim, act_dim = int(manifest["obs_dim"]), int(manifest["act_dim"])
            rows = int(manifest["rows"])
            lengths = [int(v) for v in manifest["lengths"]]
            keys = dict(manifest["keys"])
        except (KeyError, TypeError, ValueError) as err:
            raise refuse(f"manifest field missing or malformed ({type(err).__name__}: {err})") from None
        if e < 1 or obs_dim < 1 or act_dim < 1 or rows < 0:
            raise refuse(f"manifest has E={e}, obs_dim={obs_dim}, act_dim={act_dim}, rows={rows}")
        if len(lengths) != e:
            raise refuse(f"{len(lengths)} lengths for E={e} experiments")
        if any(v < 0 or v > rows for v in lengths):
            raise refuse(f"lengths {lengths} outside [0, {rows}] (length > stored capacity)")
        if rows != max(lengths, default=0):
            raise refuse(f"stored rows {rows} != max(lengths) {max(lengths, default=0)}")

        ds = cls(e, capacity=max(rows, 1), obs_dim=obs_dim, act_dim=act_dim)
        expected = ds._expected_fields(rows)
        if set(keys) != set(expected):
            raise refuse(f"keys {sorted(keys)} != expected {sorted(expected)}")
        for key, (dtype, shape) in expected.items():
            info = keys[key]
            want_dtype = str(dtype).removeprefix("torch.")
            if not isinstance(info, dict) or info.get("dtype") != want_dtype:
                got = info.get("dtype") if isinstance(info, dict) else info
                raise refuse(f"key {key!r} has dtype {got!r}, expected {want_dtype!r}")
            if list(info.get("shape", [])) != shape:
                raise refuse(f"key {key!r} has shape {info.get('shape')}, expected {shape}")
            nbytes = int(torch.Size(shape).numel()) * torch.empty((), dtype=dtype).element_size()
            file = path / _DATA_DIR / f"{key}.memmap"
            size = file.stat().st_size if file.is_file() else None
            if nbytes and size is None:
                raise refuse(f"data file {file.name} for key {key!r} is missing")
            if nbytes and size != nbytes:
                raise refuse(
                    f"data file {file.name} has {size} bytes, expected {nbytes} (truncated or corrupt)"
                )
            if verify and nbytes and info.get("sha256") != _sha256(file):
                raise refuse(f"data file {file.name} fails its sha256 check (corrupt)")
        try:
            stored = TensorDict.load_memmap(path / _DATA_DIR)
        except Exception as err:  # noqa: BLE001 - tensordict raises many types for a damaged meta.json
            raise refuse(
                f"unreadable memmap ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
            ) from None
        for key, (dtype, shape) in expected.items():
            if key not in stored:
                raise refuse(f"memmap lacks key {key!r}")
            t = stored[key]
            if t.dtype != dtype or list(t.shape) != shape:
                raise refuse(
                    f"memmap key {key!r} is {t.dtype} {list(t.shape)}, manifest says {dtype} {shape}"
                )
            ds.data[key][:, :rows] = t
        ds.length = torch.tensor(lengths, dtype=torch.int64)
        return ds
