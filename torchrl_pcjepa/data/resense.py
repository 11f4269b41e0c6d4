"""Re-sensing: write each recorded state onto its scene and cast the sensor, without stepping physics.

Inputs are our own dataset folders and stable-worldmodel HDF5 files as its ``World.collect`` writes
them: ``ep_len``, ``ep_offset``, ``action``, ``terminated``, ``truncated`` and per scene the state
columns of :data:`HDF5_LAYOUTS`. The output is a dataset folder row-aligned with the input that
keeps every source column (HDF5 columns under ``source``) beside the new ranges and targets (paper
§3.1); the file's goals and episode outcomes become the dataset's ``goal_state``, ``terminated``,
``truncated`` and reached-goal flags.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_pcjepa.data.dataset import DatasetError, DatasetWriter, open_dataset, row_template
from torchrl_pcjepa.workers import process_pool
from torchrl_pcjepa.progress import progress_bar

__all__ = ["HDF5_LAYOUTS", "read_hdf5", "resense", "replay_mismatch"]

# How each scene's stable-worldmodel 0.1.1 files hold its state, as (state columns, goal column or
# None); a file is read by the first layout whose state columns it has. Two-Room has two: the
# unregistered legacy env writes pos_agent/pos_target (beside a 6-value ``state`` of agent, target,
# energy and speed, hence first), the registered swm/TwoRoom-v1 the agent and target px as
# state/goal_state. Push-T writes the 7-d state and its goal; the MuJoCo scenes write qpos/qvel and
# no goal state (Reacher's qpos_match target is set at reset and not recorded).
HDF5_LAYOUTS = {
    "tworoom": ((("pos_agent",), "pos_target"), (("state",), "goal_state")),
    "pusht": ((("state",), "goal_state"),),
    "reacher": ((("qpos", "qvel"), None),),
    "cube": ((("qpos", "qvel"), None),),
}
_EPISODE_COLUMNS = ("ep_len", "ep_offset", "action")
_WORKER: dict = {}


def _layout(name: str, columns) -> tuple[tuple[str, ...], str | None]:
    """The first layout of scene ``name`` whose state columns are all among ``columns``."""
    return next(lay for lay in HDF5_LAYOUTS[name] if all(c in columns for c in lay[0]))


def _hdf5_states(name: str, cols: dict, path) -> tuple[np.ndarray, np.ndarray | None]:
    """``(state (N, S), goal_state (N, S) or None)`` from an HDF5 file's columns, as float64."""
    keys, goal_key = _layout(name, cols)
    state = np.concatenate([cols[k] for k in keys], 1).astype(np.float64)
    goal = cols[goal_key].astype(np.float64) if goal_key in cols else None
    if name == "tworoom":
        from envs.tworoom import ARENA

        both = state if goal is None else np.concatenate([state, goal])
        if (both < 0).any() or (both > ARENA).any():
            # The legacy env is another scene (a 512 px pymunk arena, its door in the middle of the
            # wall): placed in ours, its positions would land outside the walls or in the wrong room.
            # Its targets are drawn in the other room, across its wall at 247 px, so every legacy
            # episode reaches past 224 px.
            raise DatasetError(
                f"{path}: Two-Room positions ({keys[0]!r}) span {both.min():.1f} to {both.max():.1f} px, "
                f"outside the {ARENA:.0f} px arena of swm/TwoRoom-v1 that this scene reproduces; "
                "files of the legacy 512 px env (pos_agent/pos_target) cannot be re-sensed on it")
    if name == "pusht" and state.shape[1] == 5:
        # positions and angle only: the agent velocity does not change a scan
        state = np.concatenate([state, np.zeros((len(state), 2))], 1)
    return state, goal


def read_hdf5(path, name: str) -> tuple[dict, np.ndarray, np.ndarray]:
    """All row columns of a stable-worldmodel HDF5 file, with its episode offsets and lengths."""
    import h5py

    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DatasetError(f"{path} is not a readable HDF5 file ({err})") from None
    with f:
        missing = [[c for c in (*_EPISODE_COLUMNS, *keys) if c not in f] for keys, _ in HDF5_LAYOUTS[name]]
        if all(missing):
            raise DatasetError(f"{path} lacks the column(s) {' or '.join(map(str, missing))} needed for "
                               f"scene {name!r}; it has {sorted(f.keys())}")
        lengths, offsets = np.asarray(f["ep_len"], np.int64), np.asarray(f["ep_offset"], np.int64)
        rows = len(f["action"])
        keys = next(k for (k, _), m in zip(HDF5_LAYOUTS[name], missing) if not m)
        short = {c: len(f[c]) for c in keys if len(f[c]) != rows}
        if short:
            raise DatasetError(f"{path}: column(s) {short} do not have the {rows} rows of 'action'")
        cols = {}

        def grab(key, obj):
            if isinstance(obj, h5py.Dataset) and obj.shape and obj.shape[0] == rows:
                cols[key] = np.asarray(obj)

        f.visititems(grab)
    _check_episode_index(path, offsets, lengths, rows)
    return cols, offsets, lengths


def _check_episode_index(path, offsets: np.ndarray, lengths: np.ndarray, rows: int) -> None:
    """Refuse an episode index that would drop, duplicate or invent rows, naming the first fault."""
    if rows == 0 or len(lengths) == 0:
        raise DatasetError(f"{path} holds no episodes ({rows} rows, {len(lengths)} ep_len entries)")
    if offsets.ndim != 1 or offsets.shape != lengths.shape:
        raise DatasetError(f"{path}: ep_offset has shape {offsets.shape} and ep_len {lengths.shape}; "
                           "they need one entry per episode each")
    bad = np.flatnonzero(lengths < 1)
    if bad.size:
        raise DatasetError(f"{path}: episode {bad[0]} has ep_len {lengths[bad[0]]}; every episode needs "
                           "at least one row")
    if offsets.min() < 0 or (offsets + lengths).max() > rows:
        e = int(np.flatnonzero((offsets < 0) | (offsets + lengths > rows))[0])
        raise DatasetError(f"{path}: episode {e} spans rows {offsets[e]}..{offsets[e] + lengths[e] - 1}, "
                           f"outside the file's {rows} rows")
    overlap = np.flatnonzero(offsets[1:] < offsets[:-1] + lengths[:-1])
    if overlap.size:
        e = int(overlap[0])
        raise DatasetError(f"{path}: episode {e + 1} starts at row {offsets[e + 1]}, inside episode {e} "
                           f"(rows {offsets[e]}..{offsets[e] + lengths[e] - 1}); episodes must be in "
                           "order and must not overlap")


def _worker(name: str, sensor_cfg: dict):
    if name not in _WORKER:
        from envs import make_scene
        from torchrl_pcjepa.data.dataset import SensorConfig
        from torchrl_pcjepa.env import PointCloudEnv

        scene = make_scene(name)
        _WORKER[name] = PointCloudEnv(scene, SensorConfig(**sensor_cfg).build(scene.model))
    return _WORKER[name]


def _sense(name: str, sensor_cfg: dict, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ranges and targets of a block of states (run in a worker)."""
    env = _worker(name, sensor_cfg)
    ranges = np.empty((len(states), env.sensor.num_rays), np.float32)
    targets = np.empty((len(states), env.scene.target_dim), np.float32)
    for i, s in enumerate(states):
        ranges[i] = env.sensor.cast(env.scene.pose(s)).dist
        targets[i] = env.target_of(s)
    return ranges, targets


def _episodes_from_input(src, name: str):
    """``(episodes as [(known row columns, success)], one source row or None, origin)``."""
    path = Path(src)
    if path.is_dir():
        ds = open_dataset(path)
        ds.check_scene(name)
        episodes = [(ds.frames[s:s + n].exclude("ranges", "target"), ok)
                    for s, n, ok in ds.meta.episodes]
        return episodes, None, f"resense:{path.resolve()}"
    if not path.exists():
        raise DatasetError(f"{path} does not exist")
    cols, offsets, lengths = read_hdf5(path, name)
    state, goal = _hdf5_states(name, cols, path)
    if goal is None:  # the file names no goal state: unknown, not the origin
        goal = np.full_like(state, np.nan)
    # The env's own flags per row: terminated is the task's success, truncated the step cap.
    recorded = {k: cols[k].astype(bool) if k in cols else np.zeros(len(state), bool)
                for k in ("terminated", "truncated")}
    source = TensorDict({k.replace("/", "."): torch.from_numpy(v) for k, v in cols.items()},
                        [len(state)])
    episodes = []
    for e, (o, n) in enumerate(zip(offsets.tolist(), lengths.tolist())):
        terminated, truncated = recorded["terminated"][o:o + n], recorded["truncated"][o:o + n].copy()
        # An episode the env did not end by success was cut where its recording stops.
        truncated[-1] |= not terminated[-1]
        flags = torch.zeros(n, dtype=torch.bool)
        td = TensorDict({
            "state": torch.from_numpy(state[o:o + n]),
            "goal_state": torch.from_numpy(goal[o:o + n]),
            "action": torch.from_numpy(cols["action"][o:o + n].astype(np.float32)),
            "episode": torch.full((n,), e, dtype=torch.int64), "step": torch.arange(n),
            "is_first": flags.clone().index_fill_(0, torch.tensor([0]), True),
            "is_last": flags.clone().index_fill_(0, torch.tensor([n - 1]), True),
            "terminated": torch.from_numpy(terminated.copy()), "truncated": torch.from_numpy(truncated),
            "source": source[o:o + n],
        }, [n])
        episodes.append((td, bool(terminated.any()) if "terminated" in cols else None))
    return episodes, source[:1], f"resense:{path.resolve()}"


def resense(src, name: str, out, workers: int = 2, progress: bool = True, **sensor_kwargs):
    """Re-sense a dataset folder or HDF5 file on scene ``name`` into the folder ``out`` (resumable)."""
    from torchrl_pcjepa.env import ENV_NAMES, make_env

    if name not in HDF5_LAYOUTS:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(ENV_NAMES)}")
    env = make_env(name, **sensor_kwargs)
    episodes, source, origin = _episodes_from_input(src, name)
    dim = episodes[0][0]["state"].shape[-1]
    if dim != env.scene.state_dim:
        raise DatasetError(f"{src}: states have {dim} values, scene {name!r} needs {env.scene.state_dim}")
    width = episodes[0][0]["action"].shape[-1]
    if width != env.scene.action_dim:
        raise DatasetError(f"{src}: actions have {width} values, scene {name!r} takes {env.scene.action_dim}")
    rows = sum(td.shape[0] for td, _ in episodes)
    writer = DatasetWriter.create(Path(out), env, len(episodes), rows, origin, source=source)
    dims = (env.scene.state_dim, env.scene.action_dim, env.scene.target_dim, env.sensor.num_rays)
    todo = list(range(writer.episodes_done, len(episodes)))
    bar = progress_bar(total=rows, initial=writer.rows, desc=f"re-sensing {name}", unit="frame",
               disable=not progress)
    with process_pool(workers) as pool:
        results = pool.map(_sense, [name] * len(todo), [writer.meta.sensor] * len(todo),
                           [episodes[i][0]["state"].numpy() for i in todo])
        for i, (ranges, targets) in zip(todo, results):
            td, success = episodes[i]
            n = td.shape[0]
            full = row_template(*dims, n, None if source is None else td["source"])
            full.update(td)
            full["ranges"], full["target"] = torch.from_numpy(ranges), torch.from_numpy(targets)
            writer.append(full, success)
            bar.update(n)
    bar.close()
    return writer.finalize()


def replay_mismatch(dataset, episodes: int = 3) -> float:
    """Largest |state error| when each episode's recorded actions are replayed from its first state.

    Zero (to float precision) means the recorded states and actions determine each other through
    the simulator, so re-sensing states is equivalent to re-running the episodes. The replay runs
    on from the first state rather than restoring every row: a restore is the benchmark's (Push-T
    steps its space once after writing a state), which a running episode never does.
    """
    from envs import make_scene

    scene = make_scene(dataset.scene)
    worst = 0.0
    for start, n, _ in dataset.meta.episodes[:episodes]:
        rows = dataset.frames[start:start + n]
        scene.reset_to(rows["state"][0].numpy(), np.nan_to_num(rows["goal_state"][0].numpy()))
        for t in range(n - 1):
            scene.step(rows["action"][t].numpy())  # float32, as the env and the benchmark step it
            worst = max(worst, float(np.abs(scene.get_state() - rows["state"][t + 1].numpy()).max()))
    return worst
