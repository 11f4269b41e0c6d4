"""Dataset folders: one row per frame in a memory-mapped TensorDict, read through TorchRL's replay buffer.

A folder holds ``meta.json`` (scene, sensor, episodes, action statistics, format version) and
``frames/`` (a memory-mapped TensorDict preallocated for the planned rows). A frame stores the ray
ranges rather than the cloud: the sensor is fixed, so ``direction × range`` rebuilds the float32 cloud
bit for bit at a third of the bytes. Rows are written before ``meta.json`` is atomically replaced, so
a killed writer leaves at most rows past ``meta["rows"]``, which the next writer overwrites. Disk
space for an episode's rows is reserved before they are written, so a full disk is an error that
names the file rather than a crash of the mapping.

A reader takes a folder as untrusted input and never writes to it: the frame files are mapped
read-only, and ``meta.json`` is checked on opening against what is on disk (every frame file listed,
inside the folder and no symbolic link, with the size its shape needs; episodes that tile the
recorded rows and whose first and last flags agree with the frames).

Row keys: ``episode``, ``step``, ``state``, ``action`` (the action taken at this frame, zeros on the
last one), ``ranges``, ``target``, ``goal_state``, ``is_first``, ``is_last``, ``terminated``
(success), ``truncated``, and for re-sensed files the source columns under ``source``.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer, TensorStorage

from envs import Mount
from torchrl_pcjepa.atomic import WriteError, atomic_write
from torchrl_pcjepa.sensor import SENTINEL, RangeSensor

__all__ = ["FORMAT", "VERSION", "DatasetError", "SensorConfig", "DatasetWriter", "Dataset",
           "open_dataset", "ranges_to_cloud"]

FORMAT = "torchrl-pcjepa-dataset"
VERSION = 1
META = "meta.json"
FRAMES = "frames"


class DatasetError(ValueError):
    """A folder that is not, or no longer, a readable dataset."""


@dataclass
class SensorConfig:
    """What it takes to rebuild the sensor a dataset was cast with."""

    width: int
    height: int
    mount: dict
    geomgroup: list
    min_alpha: float
    directions_sha1: str = ""

    @classmethod
    def of(cls, sensor: RangeSensor) -> "SensorConfig":
        return cls(sensor.width, sensor.height, asdict(sensor.mount), [int(g) for g in sensor.geomgroup],
                   float(sensor.min_alpha), _sha1(sensor.directions_sensor))

    def build(self, model) -> RangeSensor:
        mount = Mount(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.mount.items()})
        return RangeSensor(model, mount, self.width, self.height, tuple(self.geomgroup), self.min_alpha)


def _sha1(a: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()


def ranges_to_cloud(ranges: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """``(..., N)`` float32 ranges and ``(N, 3)`` sensor-frame directions → ``(..., N, 3)`` clouds.

    The same float32 product as :meth:`RangeSensor.to_points`, so the env's cloud is reproduced exactly.
    """
    cloud = directions * ranges.unsqueeze(-1)
    return torch.where((ranges < 0).unsqueeze(-1), torch.full_like(cloud, SENTINEL), cloud)


def row_template(state_dim: int, action_dim: int, target_dim: int, num_rays: int,
                 rows: int, source: TensorDict | None = None) -> TensorDict:
    """An all-zero TensorDict of ``rows`` frames with the dataset's row keys."""
    td = TensorDict({
        "episode": torch.zeros(rows, dtype=torch.int64),
        "step": torch.zeros(rows, dtype=torch.int64),
        "state": torch.zeros(rows, state_dim, dtype=torch.float64),
        "goal_state": torch.zeros(rows, state_dim, dtype=torch.float64),
        "action": torch.zeros(rows, action_dim, dtype=torch.float32),
        "ranges": torch.zeros(rows, num_rays, dtype=torch.float32),
        "target": torch.zeros(rows, target_dim, dtype=torch.float32),
        "is_first": torch.zeros(rows, dtype=torch.bool),
        "is_last": torch.zeros(rows, dtype=torch.bool),
        "terminated": torch.zeros(rows, dtype=torch.bool),
        "truncated": torch.zeros(rows, dtype=torch.bool),
    }, [rows])
    if source is not None:
        td["source"] = source
    return td


@dataclass
class Meta:
    """The contents of ``meta.json``."""

    scene: str
    sensor: dict
    state_dim: int
    action_dim: int
    target_dim: int
    num_rays: int
    capacity: int
    planned_episodes: int
    origin: str
    rows: int = 0
    episodes: list = field(default_factory=list)  # [start row, frames, success]
    action_mean: list | None = None
    action_std: list | None = None
    complete: bool = False
    files: dict = field(default_factory=dict)  # memmap file → bytes, checked before mapping
    extra: dict = field(default_factory=dict)
    format: str = FORMAT
    version: int = VERSION

    def write(self, folder: Path) -> None:
        atomic_write(folder / META, lambda tmp: tmp.write_text(json.dumps(asdict(self))))

    @classmethod
    def read(cls, folder: Path) -> "Meta":
        path = folder / META
        if not folder.is_dir():
            raise DatasetError(f"{folder} is not a dataset folder: it does not exist")
        if not path.exists():
            raise DatasetError(f"{folder} is not a dataset folder: it has no {META}")
        try:
            raw = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise DatasetError(f"{path} is truncated or corrupt: {err}") from None
        if not isinstance(raw, dict):
            raise DatasetError(f"{path} is not a dataset description: it holds a JSON {type(raw).__name__}")
        if raw.get("format") != FORMAT:
            raise DatasetError(f"{folder} holds a foreign format {raw.get('format')!r}, not {FORMAT!r}")
        if raw.get("version") != VERSION:
            raise DatasetError(f"{folder} has format version {raw.get('version')}, this library "
                               f"reads version {VERSION}")
        try:
            meta = cls(**raw)
        except TypeError as err:  # fields missing or unknown
            raise DatasetError(f"{path} is malformed: {err}") from None
        meta.check(path)
        return meta

    def check(self, path: Path) -> None:
        """Refuse entries of the wrong type and episodes that do not tile the recorded rows in order."""
        for name in ("state_dim", "action_dim", "target_dim", "num_rays", "capacity", "planned_episodes", "rows"):
            value = getattr(self, name)
            if not _whole(value) or value < 0:
                raise DatasetError(f"{path}: {name!r} must be a whole number >= 0, got {value!r}")
        if self.rows > self.capacity:
            raise DatasetError(f"{path} records {self.rows} rows, more than the {self.capacity} its frame "
                               "files hold")
        if not isinstance(self.files, dict) or not all(isinstance(k, str) and _whole(v) for k, v in self.files.items()):
            raise DatasetError(f"{path}: 'files' must map frame file names to their sizes in bytes")
        if not isinstance(self.episodes, list):
            raise DatasetError(f"{path}: 'episodes' must be a list of [start row, frames, success]")
        end = 0
        for e, ep in enumerate(self.episodes):
            if not (isinstance(ep, list) and len(ep) == 3 and _whole(ep[0]) and _whole(ep[1])
                    and (ep[2] is None or isinstance(ep[2], bool))):
                raise DatasetError(f"{path}: episode {e} is {ep!r}, not [start row, frames, success]")
            if ep[0] != end or ep[1] < 1:
                raise DatasetError(f"{path}: episode {e} spans rows {ep[0]}..{ep[0] + ep[1] - 1}; episodes "
                                   f"must follow each other from row 0 with at least one frame each "
                                   f"(this one should start at row {end})")
            end = ep[0] + ep[1]
        if end != self.rows:
            raise DatasetError(f"{path}: its episodes cover {end} rows, it records {self.rows}")
        for name in ("action_mean", "action_std"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, list) or len(value) != self.action_dim or not all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in value)):
                raise DatasetError(f"{path}: {name!r} must be {self.action_dim} finite numbers, got {value!r}")


# What posix_fallocate answers on a file system that does not reserve blocks.
_NO_FALLOCATE = (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL)


def _whole(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


class DatasetWriter:
    """Creates a dataset folder, or reopens an unfinished one, and appends whole episodes.

    Examples:
        >>> import tempfile
        >>> from torchrl_pcjepa import make_env
        >>> env = make_env("tworoom")
        >>> w = DatasetWriter.create(tempfile.mkdtemp() + "/d", env, planned_episodes=1, capacity=3,
        ...                          origin="example")
        >>> w.rows
        0
    """

    def __init__(self, folder: Path, meta: Meta, frames: TensorDict) -> None:
        self.folder, self.meta, self.frames = folder, meta, frames

    @property
    def rows(self) -> int:
        return self.meta.rows

    @property
    def episodes_done(self) -> int:
        return len(self.meta.episodes)

    @classmethod
    def create(cls, folder, env, planned_episodes: int, capacity: int, origin: str,
               extra: dict | None = None, source: TensorDict | None = None) -> "DatasetWriter":
        """Start a dataset for ``planned_episodes`` episodes in at most ``capacity`` rows, or resume
        the unfinished one already in ``folder`` if it was started with the same settings.

        ``source`` is one row of extra columns (kept under ``source``) that every row will carry."""
        folder = Path(folder)
        sensor_cfg = json.loads(json.dumps(asdict(SensorConfig.of(env.sensor))))  # as stored
        if (folder / META).exists():
            meta = Meta.read(folder)
            mismatch = {k: (getattr(meta, k), v) for k, v in
                        (("scene", env.scene.name), ("planned_episodes", planned_episodes),
                         ("origin", origin), ("sensor", sensor_cfg)) if getattr(meta, k) != v}
            if mismatch:
                raise DatasetError(f"{folder} holds a different dataset; differing settings "
                                   f"(stored, requested): {mismatch}")
            return cls(folder, meta, _open_frames(folder, meta, writable=True))
        if folder.exists() and any(folder.iterdir()):
            raise DatasetError(f"{folder} is not empty and is not a dataset folder; choose another --out")
        if folder.exists() and not os.access(folder, os.W_OK):
            raise DatasetError(f"{folder} is not writable; choose another --out")
        # Built beside the folder and renamed into place once meta.json is written, so a kill
        # while the frame files are laid out leaves no half-made folder that a rerun would refuse.
        staging = folder.with_name(f".{folder.name}.creating")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        scene = env.scene
        meta = Meta(scene.name, sensor_cfg, scene.state_dim, scene.action_dim, scene.target_dim,
                    env.sensor.num_rays, capacity, planned_episodes, origin, extra=extra or {})
        # One zero row expanded to the capacity: memmap_like reads only shapes and dtypes, so the
        # frame files are laid out without ever holding ``capacity`` rows (40 kB each) in memory.
        template = row_template(meta.state_dim, meta.action_dim, meta.target_dim, meta.num_rays,
                                1, None if source is None else source[:1]).expand(capacity)
        template.memmap_like(str(staging / FRAMES))
        meta.files = {str(p.relative_to(staging)): p.stat().st_size
                      for p in sorted((staging / FRAMES).glob("**/*.memmap"))}
        meta.write(staging)
        if folder.exists():
            folder.rmdir()  # empty, checked above
        staging.rename(folder)
        return cls(folder, meta, _open_frames(folder, meta, writable=True))

    def append(self, episode: TensorDict, success: bool | None) -> None:
        """Write one whole episode (a TensorDict of its frames) and record it."""
        n = episode.shape[0]
        start = self.meta.rows
        if start + n > self.meta.capacity:
            raise DatasetError(f"episode of {n} frames does not fit: {self.meta.capacity - start} rows left")
        self._reserve(start, n)
        self.frames[start:start + n] = episode
        self.meta.rows = start + n
        self.meta.episodes.append([start, n, None if success is None else bool(success)])
        self.meta.write(self.folder)

    def _reserve(self, start: int, n: int) -> None:
        """Allocate disk blocks for rows ``start … start + n − 1`` of every frame file: the files are
        sparse, and writing a mapped page the disk has no room for kills the process (SIGBUS)."""
        for name in self.meta.files:
            path = self.folder / name
            row = path.stat().st_size // self.meta.capacity
            fd = os.open(path, os.O_RDWR)
            try:
                os.posix_fallocate(fd, start * row, n * row)
            except OSError as err:
                if err.errno not in _NO_FALLOCATE:  # a file system that cannot reserve writes as before
                    raise WriteError(err.errno, f"cannot write {path}: {os.strerror(err.errno)}") from None
            finally:
                os.close(fd)

    def finalize(self) -> "Dataset":
        """Compute the action statistics, mark the dataset complete and return it opened."""
        actions = self.frames["action"][: self.meta.rows][~self.frames["is_last"][: self.meta.rows]]
        if actions.shape[0] == 0:
            raise DatasetError(f"{self.folder}: no actions recorded")
        self.meta.action_mean = actions.double().mean(0).tolist()
        self.meta.action_std = actions.double().std(0).clamp_min(1e-6).tolist()
        self.meta.complete = True
        self.meta.write(self.folder)
        return open_dataset(self.folder)


def _check_files(folder: Path, meta: Meta) -> None:
    """Every frame file on disk is listed in ``meta.files`` with its size, and every listed one is a
    regular file inside ``frames/``: mapping would silently re-extend a cut file with zeros, and a
    link would read (or, for a writer, write) a file outside the dataset."""
    frames = folder / FRAMES
    if frames.is_symlink() or not (frames / "meta.json").is_file():
        raise DatasetError(f"{folder} is truncated: {FRAMES}/ is missing" if not frames.is_symlink() else
                           f"{folder}: {FRAMES}/ is a symbolic link; a dataset holds its own frames")
    for root, dirs, files in os.walk(frames):
        for name in dirs + files:
            p = Path(root, name)
            if p.is_symlink():
                raise DatasetError(f"{folder}: {p.relative_to(folder)} is a symbolic link; a dataset holds "
                                   "its own frames")
    on_disk = {str(p.relative_to(folder)) for p in frames.glob("**/*.memmap")}
    listed = set(meta.files)
    if on_disk != listed:
        odd = sorted(listed - on_disk) or sorted(on_disk - listed)
        raise DatasetError(f"{folder}: meta.json lists frame files {sorted(listed)[:3]}…, {FRAMES}/ holds "
                           f"{sorted(on_disk)[:3]}… (first difference: {odd[0]}); the dataset is damaged")
    for name, size in meta.files.items():
        f = folder / name
        if f.stat().st_size != size:
            raise DatasetError(f"{folder} is truncated: {name} has {f.stat().st_size} bytes, {size} expected")


def _leaf_file(folder: Path, key) -> Path:
    return folder / FRAMES / Path(*((key,) if isinstance(key, str) else key)).with_suffix(".memmap")


def _map_read_only(folder: Path, layout: TensorDict) -> TensorDict:
    """The frames as tensors over read-only shared mappings of their files (``layout``: the frames'
    structure on the meta device): a reader cannot change the files, and, unlike a copy-on-write
    mapping, a file larger than the memory maps."""
    leaves = {}
    for key, meta_tensor in layout.items(include_nested=True, leaves_only=True):
        dtype = torch.empty(0, dtype=meta_tensor.dtype).numpy().dtype
        array = np.memmap(_leaf_file(folder, key), dtype=dtype, mode="r", shape=tuple(meta_tensor.shape))
        with warnings.catch_warnings():  # read-only on purpose: a write is a crash, not a change
            warnings.simplefilter("ignore", UserWarning)
            leaves[key] = torch.from_numpy(array)
    td = TensorDict({}, layout.batch_size)
    for key, value in leaves.items():
        td[key] = value
    return td


def _check_layout(folder: Path, meta: Meta, layout: TensorDict) -> None:
    """The frames hold the row keys, with the sizes ``meta.json`` records and the files' bytes."""
    want = row_template(meta.state_dim, meta.action_dim, meta.target_dim, meta.num_rays, 1)
    if layout.batch_size[:1] != torch.Size([meta.capacity]):
        raise DatasetError(f"{folder}: {FRAMES}/ holds {layout.batch_size[0] if layout.batch_dims else 0} rows, "
                           f"meta.json records a capacity of {meta.capacity}")
    for key, t in want.items():
        have = layout.get(key, None)
        if have is None or have.shape[1:] != t.shape[1:] or have.dtype != t.dtype:
            got = "nothing" if have is None else f"{have.dtype} {tuple(have.shape[1:])}"
            raise DatasetError(f"{folder}: frame column {key!r} should be {t.dtype} {tuple(t.shape[1:])} per "
                               f"row, {FRAMES}/ holds {got}")
    for key, t in layout.items(include_nested=True, leaves_only=True):
        name = str(_leaf_file(folder, key).relative_to(folder))
        need = t.numel() * t.element_size()
        if meta.files.get(name) != need:
            raise DatasetError(f"{folder}: {name} should hold {need} bytes for its {tuple(t.shape)} values, "
                               f"meta.json records {meta.files.get(name)}")


def _open_frames(folder: Path, meta: Meta, writable: bool = False) -> TensorDict:
    _check_files(folder, meta)
    try:
        layout = TensorDict.load_memmap(str(folder / FRAMES), device="meta", allow_pickle=False)
    except Exception as err:  # unreadable frame metadata
        raise DatasetError(f"{folder} is truncated: cannot map {FRAMES}/ ({err})") from None
    _check_layout(folder, meta, layout)
    if writable:
        return TensorDict.load_memmap(str(folder / FRAMES), mode="r+", allow_pickle=False)
    return _map_read_only(folder, layout)


def _check_episode_flags(folder: Path, meta: Meta, frames: TensorDict) -> None:
    """Each recorded episode starts on a first frame, ends on a last one and holds no other first
    frame: ``meta.json`` cannot merge, split or shift the episodes the frames record."""
    first, last = frames["is_first"][:meta.rows], frames["is_last"][:meta.rows]
    starts = torch.tensor([s for s, _, _ in meta.episodes], dtype=torch.int64)
    ends = torch.tensor([s + n - 1 for s, n, _ in meta.episodes], dtype=torch.int64)
    firsts, lasts = first.nonzero().flatten(), last.nonzero().flatten()
    if not (torch.equal(firsts, starts) and torch.equal(lasts, ends)):
        raise DatasetError(f"{folder}: meta.json records {len(starts)} episodes, the frames' first and last "
                           f"flags mark {len(firsts)} (starting at rows {firsts[:5].tolist()}…); the "
                           "episode table does not describe these frames")


class Dataset:
    """A finished dataset folder: metadata, memory-mapped frames, and a TorchRL replay buffer.

    Examples:
        >>> ds = open_dataset("data/tworoom")              # doctest: +SKIP
        >>> ds.replay_buffer(batch_size=32).sample()["ranges"].shape   # doctest: +SKIP
        torch.Size([32, 10000])
    """

    def __init__(self, folder: Path, meta: Meta, frames: TensorDict) -> None:
        self.folder, self.meta = folder, meta
        self.frames = frames[: meta.rows]

    def __len__(self) -> int:
        return self.meta.rows

    @property
    def scene(self) -> str:
        return self.meta.scene

    @property
    def episode_bounds(self) -> torch.Tensor:
        """``(E, 2)`` start row and frame count of each episode."""
        return torch.tensor([[s, n] for s, n, _ in self.meta.episodes], dtype=torch.int64)

    def replay_buffer(self, **kwargs) -> TensorDictReplayBuffer:
        """The frames as a ``TensorDictReplayBuffer`` over the memory-mapped storage (no copy)."""
        return TensorDictReplayBuffer(storage=TensorStorage(self.frames), **kwargs)

    def sensor(self, model) -> RangeSensor:
        """Rebuild the dataset's sensor on a scene model and check it casts the same rays."""
        cfg = SensorConfig(**self.meta.sensor)
        sensor = cfg.build(model)
        if _sha1(sensor.directions_sensor) != cfg.directions_sha1:
            raise DatasetError(f"{self.folder}: the rebuilt sensor's rays differ from the recorded ones")
        return sensor

    def ground_plane(self) -> tuple[float, float, float, float]:
        """The scene's ground plane in the frame of this dataset's sensor, as ``(n, d)`` (a point
        ``p`` stands ``n·p + d`` above it; :meth:`RangeSensor.ground_plane`)."""
        from envs import make_scene

        scene = make_scene(self.scene)
        return self.sensor(scene.model).ground_plane(scene.model, scene.ground_geoms[0])

    def directions(self) -> torch.Tensor:
        """Sensor-frame ray directions ``(N, 3)``, rebuilt from the sensor configuration."""
        from envs import make_scene

        return torch.from_numpy(self.sensor(make_scene(self.scene).model).directions_sensor)

    def check_scene(self, name: str) -> None:
        """Refuse use with another scene than the one recorded."""
        if name != self.scene:
            raise DatasetError(f"{self.folder} was recorded on scene {self.scene!r}, not {name!r}")


def open_dataset(folder) -> Dataset:
    """Open a finished dataset folder, with clear errors for empty, foreign, truncated or unfinished ones."""
    folder = Path(folder)
    meta = Meta.read(folder)
    frames = _open_frames(folder, meta)
    _check_episode_flags(folder, meta, frames)
    if not meta.complete:
        raise DatasetError(f"{folder} is unfinished ({len(meta.episodes)} of {meta.planned_episodes} "
                           "episodes); run the same command again to resume it")
    if meta.rows == 0:
        raise DatasetError(f"{folder} is empty: it holds no frames")
    if meta.action_mean is None or meta.action_std is None:
        raise DatasetError(f"{folder} is marked complete but records no action statistics")
    return Dataset(folder, meta, frames)
