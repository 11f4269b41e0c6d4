"""The paper's evaluation protocol (docs/planning.md): success on fixed start–goal pairs of a dataset.

Per seed, start rows are drawn once from the dataset among frames whose episode continues 25 env
steps further; the goal is that later frame (its state for the success rule, its cloud encoded as the
goal latent). Every model, planner and the Random baseline see the same lists for the same seeds.
An episode starts from the start state, runs for a budget of 50 env steps (blocks of 5 raw actions,
replanning every 5 blocks) and succeeds when the env reports ``terminated`` at any step. Each
episode is seeded by its own number, so its outcome depends neither on the worker that runs it nor
on the episodes before it; with an output folder every finished episode is journaled there, and a
run that was killed resumes where it stopped. A journal is identified by content (the SHA-256 of the
model's weights and card, of the dataset's ``meta.json`` and of the task list), so a checkpoint or
dataset replaced under the same path is refused instead of mixed in; a journal written before cards
carried their seal or datasets their data policy names the same content by the file as it was then
(:func:`identity_aliases`), and resumes. The journal's first line and
``results.json`` record the package versions they ran under (information: a resume under other
versions is not refused, and the summary records those of the run that finished it).

Sensor degradations (paper Table 3) apply :class:`~torchrl_pcjepa.transforms.RangeNoise` and
:class:`~torchrl_pcjepa.transforms.ReturnDropout` to the observed clouds, or to the observed and the
goal clouds (``scope="both"``), reseeded by each episode's number so a degraded run reproduces.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_pcjepa.atomic import WriteError, atomic_write
from torchrl_pcjepa.paths import recorded_path
from torchrl_pcjepa.data.dataset import open_dataset
from torchrl_pcjepa.versions import package_versions
from torchrl_pcjepa.workers import process_pool, usable_cores
from torchrl_pcjepa.progress import progress_bar

__all__ = ["EvalConfig", "PAPER_SEEDS", "parse_seeds", "start_goal_pairs", "evaluate", "run_episode",
           "mpc_policy", "play_episode", "play_episodes", "run_episodes", "perturbed", "run_identity", "seed_task_hashes"]

PAPER_SEEDS = (1, 25, 35, 36, 40, 42, 65, 80, 83, 99)


# Episode seeds are 1000·seed + index, and torch and numpy take seeds below 2**63 and 2**32 · 1000.
MAX_SEED = 2**32 - 1


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"10"`` → the first 10 of the paper's seeds; ``"0,1,2"`` → exactly those seeds.

    Examples:
        >>> parse_seeds("3"), parse_seeds("7, 3")
        ((1, 25, 35), (7, 3))
    """
    parts = [x.strip() for x in text.split(",") if x.strip()]
    if not parts or not all(x.isdigit() for x in parts):
        raise ValueError(f"--seeds {text}: give a count N or a comma-separated list of non-negative whole numbers")
    if "," not in text:
        n = int(parts[0])
        if not 1 <= n <= len(PAPER_SEEDS):
            raise ValueError(f"--seeds {n}: a count takes the first N of the paper's {len(PAPER_SEEDS)} "
                             f"seeds {list(PAPER_SEEDS)}; give an explicit list (e.g. 0,1,2) for others")
        return PAPER_SEEDS[:n]
    seeds = tuple(int(x) for x in parts)
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text}: seeds must be distinct")
    if max(seeds) > MAX_SEED:
        raise ValueError(f"--seeds {text}: a seed is at most {MAX_SEED}")
    return seeds


SCOPES = ("obs", "both")
GOALS = ("cloud", "target")


@dataclass
class EvalConfig:
    """The protocol's defaults (docs/planning.md): the paper's ten seeds, 50 episodes each, clean scans.

    ``noise`` (range noise as a fraction of the frame's extent, paper 0.0025 and 0.005) and
    ``dropout`` (the share of returns turned into misses, paper 0.25 and 0.5) degrade the observed
    clouds, and with ``scope="both"`` the goal cloud too.
    """

    seeds: tuple[int, ...] = PAPER_SEEDS
    episodes: int = 50
    goal_offset: int = 25
    budget: int = 50
    planner: str = "ours"
    policy: str = "mpc"  # or "random"
    receding: int = 5
    noise: float = 0.0
    dropout: float = 0.0
    scope: str = "obs"
    goal: str = "cloud"  # or "target": the goal latent from goal_target through goal_ckpt's head
    goal_ckpt: str | None = None

    def __post_init__(self) -> None:
        if self.goal not in GOALS:
            raise ValueError(f"goal must be one of {GOALS}, got {self.goal!r}")
        if (self.goal == "target") != (self.goal_ckpt is not None):
            raise ValueError("--goal target plans through a target head: give --goal-ckpt (and only then)")
        if self.goal == "target" and self.policy == "random":
            raise ValueError("the random policy has no goal latent: --goal target needs --policy mpc")
        if self.scope not in SCOPES:
            raise ValueError(f"scope must be one of {SCOPES}, got {self.scope!r}")
        if not 0 <= self.noise < 1:
            raise ValueError(f"noise is a fraction of the frame's extent in [0, 1), got {self.noise}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout is the share of returns dropped, in [0, 1), got {self.dropout}")
        if self.policy == "random" and (self.noise or self.dropout):
            raise ValueError("the random policy does not look at the scans: degrading them changes nothing")


def perturbed(env, cfg: EvalConfig):
    """``env`` with ``cfg``'s degradations on its clouds (``env`` itself when there are none)."""
    from torchrl.envs import Compose, TransformedEnv

    from torchrl_pcjepa.transforms import RangeNoise, ReturnDropout

    keys = ["point_cloud"] + (["goal_point_cloud"] if cfg.scope == "both" else [])
    parts = ([RangeNoise(cfg.noise, keys)] if cfg.noise else []) + \
        ([ReturnDropout(cfg.dropout, keys)] if cfg.dropout else [])
    return TransformedEnv(env, Compose(*parts)) if parts else env


def _reseed_perturbations(env, seed: int) -> None:
    from torchrl.envs import TransformedEnv

    from torchrl_pcjepa.transforms import CloudPerturbation

    while isinstance(env, TransformedEnv):
        for t in env.transform.modules():  # a Compose and its parts, or the one transform
            if isinstance(t, CloudPerturbation):
                t.reseed(seed)
        env = env.base_env


def _sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def seed_task_hashes(tasks) -> dict[str, str]:
    """SHA-256 of each seed's task list (episode numbers, start and goal states), by seed: two runs
    hold the same lists for a seed whatever order their seeds came in."""
    per_seed: dict = {}
    for seed, start, goal, number in tasks:
        h = per_seed.setdefault(str(seed), hashlib.sha256())
        h.update(np.asarray([seed, number], np.int64).tobytes())
        h.update(np.ascontiguousarray(start, np.float64).tobytes())
        h.update(np.ascontiguousarray(goal, np.float64).tobytes())
    return {seed: h.hexdigest() for seed, h in per_seed.items()}


def dataset_meta_shas(folder) -> set[str]:
    """The SHA-256s that name the dataset in ``folder`` in a journal: that of its ``meta.json`` and,
    for data collected with the scene's default data policy, that of the same file as it was written
    before collections recorded their policy (``extra.policy``), so an evaluation journaled then
    resumes on the same data collected today.

    Examples:
        >>> import json, tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> _ = (d / "meta.json").write_text(json.dumps({"scene": "reacher", "extra": {"seed": 0}}))
        >>> before = dataset_meta_shas(d)
        >>> _ = (d / "meta.json").write_text(json.dumps({"scene": "reacher", "extra": {"seed": 0, "policy": {}}}))
        >>> before < dataset_meta_shas(d)
        True
    """
    raw = (Path(folder) / "meta.json").read_bytes()
    shas = {hashlib.sha256(raw).hexdigest()}
    meta = json.loads(raw)
    extra = meta.get("extra")
    if isinstance(extra, dict) and extra.get("policy") == {}:
        del extra["policy"]  # the key was added last, so the rest keeps its order
        shas.add(hashlib.sha256(json.dumps(meta).encode()).hexdigest())
    return shas


def card_shas(path) -> set[str]:
    """The SHA-256s that name the card at ``path`` in a journal: that of the file and that of the
    same card as written before cards were sealed (without ``card_sha256``), so an evaluation
    journaled then resumes with the card that only gained its seal since."""
    raw = Path(path).read_bytes()
    card = json.loads(raw)
    card.pop("card_sha256", None)
    unsealed = json.dumps(card, indent=1, allow_nan=False).encode()  # as save_world_model writes it
    return {hashlib.sha256(raw).hexdigest(), hashlib.sha256(unsealed).hexdigest()}


def identity_aliases(ds, ckpt=None, goal_ckpt=None) -> dict[str, set[str]]:
    """Other hashes an older journal may record for this run's dataset and cards
    (:func:`dataset_meta_shas`, :func:`card_shas`), by identity key."""
    out = {"dataset_meta_sha256": dataset_meta_shas(ds.folder)}
    if ckpt is not None:
        out["card_sha256"] = card_shas(Path(ckpt).with_suffix(".json"))
    if goal_ckpt is not None:
        out["goal_card_sha256"] = card_shas(Path(goal_ckpt).with_suffix(".json"))
    return out


def run_identity(ds, tasks, ckpt=None, goal_ckpt=None) -> dict:
    """What a run is, by content: SHA-256 of the dataset's ``meta.json``, of the task list
    (seed, episode number, start and goal states) and, for a model (and a target head), of its
    card and weights."""
    h = hashlib.sha256()
    for seed, start, goal, number in tasks:
        h.update(np.asarray([seed, number], np.int64).tobytes())
        h.update(np.ascontiguousarray(start, np.float64).tobytes())
        h.update(np.ascontiguousarray(goal, np.float64).tobytes())
    ident = {"dataset_meta_sha256": _sha256_file(Path(ds.folder) / "meta.json"), "tasks_sha256": h.hexdigest()}
    if ckpt is not None:
        card = Path(ckpt).with_suffix(".json")
        ident["card_sha256"] = _sha256_file(card)
        ident["weights_sha256"] = _sha256_file(card.with_name(json.loads(card.read_text())["weights"]))
    if goal_ckpt is not None:
        card = Path(goal_ckpt).with_suffix(".json")
        ident["goal_card_sha256"] = _sha256_file(card)
        ident["goal_weights_sha256"] = _sha256_file(card.with_name(json.loads(card.read_text())["weights"]))
    return ident


def start_goal_pairs(ds, seed: int, episodes: int, offset: int = 25) -> np.ndarray:
    """``(episodes, 2)`` start and goal rows of one seed (same episode, ``offset`` steps apart)."""
    starts = [s + t for s, n, _ in ds.meta.episodes for t in range(n - offset)]
    if not starts:
        raise ValueError(f"{ds.folder}: no episode is longer than the goal offset of {offset} steps")
    rng = np.random.default_rng(seed)
    rows = np.asarray(starts)[rng.choice(len(starts), episodes, replace=len(starts) < episodes)]
    return np.stack([rows, rows + offset], 1)


_WORKER: dict = {}


def mpc_policy(env, model, action_mean, action_std, cfg: EvalConfig, goal_head=None):
    """The real env wrapped for latent MPC and the policy that plans on it, for an in-memory model;
    with ``goal_head`` (a target head) the goal latent comes from the env's ``goal_target``."""
    from torchrl_pcjepa.planning import LatentEnv, LatentMPC, TargetToLatent, make_planner, mpc_env

    policy = LatentMPC(make_planner(cfg.planner, LatentEnv(model, action_mean, action_std)), cfg.receding)
    return mpc_env(env, policy, None if goal_head is None else TargetToLatent(goal_head)), policy


def _setup(ckpt, scene: str, cfg: EvalConfig, trust: bool = False, backbone=None, copies: int = 1):
    """This worker's ``copies`` envs for ``cfg`` (each its own scene, degradations and latent
    transforms) and the one policy they share (None for Random), built once and kept."""
    key = (ckpt, scene, cfg.planner, cfg.policy, cfg.noise, cfg.dropout, cfg.scope, cfg.goal_ckpt, trust)
    from torchrl_pcjepa.env import make_env

    def real_env():
        return perturbed(make_env(scene, max_episode_steps=10 * cfg.budget), cfg)

    if key not in _WORKER:
        env = real_env()
        if cfg.policy == "random":
            _WORKER[key] = ([env], None, None)
        else:
            from torchrl_pcjepa.models import load_world_model

            wm = load_world_model(ckpt, env=env, backbone=backbone, trust=trust)
            head = None
            if cfg.goal_ckpt is not None:
                from torchrl_pcjepa.models.target import load_target_head

                head = load_target_head(cfg.goal_ckpt, wm, trust=trust)
            env, policy = mpc_policy(env, wm.model, wm.action_mean, wm.action_std, cfg, head)
            _WORKER[key] = ([env], policy, head)
    envs, policy, head = _WORKER[key]
    if policy is not None:
        from torchrl_pcjepa.planning import TargetToLatent, mpc_env

        while len(envs) < copies:
            envs.append(mpc_env(real_env(), policy, None if head is None else TargetToLatent(head)))
    return envs[:copies], policy


def play_episode(env, policy, cfg: EvalConfig, start: np.ndarray, goal: np.ndarray,
                 seed: int) -> tuple[bool, list[float]]:
    """One protocol episode on ``env`` with ``policy`` (None: uniform random actions)."""
    td = TensorDict({"state": torch.from_numpy(start), "goal_state": torch.from_numpy(goal)}, [])
    torch.manual_seed(seed)
    _reseed_perturbations(env, seed)
    if policy is None:
        td = env.reset(td, set_state=True)
        rng = np.random.default_rng(seed)
        for _ in range(cfg.budget):
            td = env.step(td.set("action", torch.from_numpy(rng.uniform(-1, 1, env.scene.action_dim)
                                                           .astype(np.float32))))["next"]
            if td["terminated"].item():
                return True, []
        return False, []
    if cfg.budget % policy.frameskip:
        raise ValueError(f"the budget of {cfg.budget} env steps is not a whole number of the model's "
                         f"{policy.frameskip}-step blocks")
    policy.set_seed(seed)
    policy.solve_times = []
    td = env.reset(td, set_state=True)
    rollout = env.rollout(cfg.budget // policy.frameskip, policy, tensordict=td, auto_reset=False,
                          break_when_any_done=True)
    return bool(rollout["next", "terminated"].any()), policy.solve_times


def play_episodes(envs, policy, cfg: EvalConfig, starts, goals, seeds) -> list[tuple[bool, list[float]]]:
    """Several protocol episodes in lockstep, one per env of ``envs`` (each an :func:`mpc_env` of
    ``policy``), their CEM solves batched into one planner call: ``(success, solve seconds)`` each.

    Each episode draws its candidates from its own generator seeded by its number
    (:meth:`LatentMPC.set_seeds`) and leaves the batch when it ends, so it plans what it plans
    alone in :func:`play_episode`, up to the summation order of the batched matrix products
    (benchmarks/eval.py counts the episodes whose outcome is unchanged). An episode's solve seconds
    are its share of each batched call (the call's wall time over the envs in it).
    """
    from torchrl.envs.utils import step_mdp

    if not len(envs) == len(starts) == len(goals) == len(seeds):
        raise ValueError(f"{len(envs)} envs for {len(starts)} starts, {len(goals)} goals and {len(seeds)} seeds")
    if cfg.budget % policy.frameskip:
        raise ValueError(f"the budget of {cfg.budget} env steps is not a whole number of the model's "
                         f"{policy.frameskip}-step blocks")
    policy.set_seeds(seeds)
    tds = []
    for env, start, goal, seed in zip(envs, starts, goals, seeds):
        torch.manual_seed(seed)  # as play_episode: what draws from the global generator at reset
        _reseed_perturbations(env, seed)
        td = TensorDict({"state": torch.from_numpy(start), "goal_state": torch.from_numpy(goal)}, [])
        tds.append(env.reset(td, set_state=True))
    success, times = [False] * len(envs), [[] for _ in envs]
    active = list(range(len(envs)))
    for _ in range(cfg.budget // policy.frameskip):
        solved = len(policy.solve_times)
        acted = policy(torch.stack([tds[i] for i in active]))
        if len(policy.solve_times) > solved:
            for i in active:
                times[i].append(policy.solve_times[-1] / len(active))
        still = []
        for j, i in enumerate(active):
            td = envs[i].step(acted[j])
            if td["next", "terminated"].any():
                success[i] = True
            elif not td["next", "done"].any():
                tds[i] = step_mdp(td, keep_other=True, exclude_action=False)
                still.append(j)
        if len(still) < len(active):
            policy.keep_rows(still)
            active = [active[j] for j in still]
        if not active:
            break
    return list(zip(success, times))


def run_episode(ckpt, scene: str, cfg: EvalConfig, start: np.ndarray, goal: np.ndarray,
                seed: int, trust: bool = False, backbone=None) -> tuple[bool, list[float]]:
    """One evaluation episode of a checkpoint (or Random): ``(success, CEM solve times in seconds)``."""
    (env,), policy = _setup(ckpt, scene, cfg, trust, backbone)
    return play_episode(env, policy, cfg, start, goal, seed)


def run_episodes(ckpt, scene: str, cfg: EvalConfig, starts, goals, seeds, trust: bool = False,
                 backbone=None) -> list[tuple[bool, list[float]]]:
    """Several evaluation episodes of a checkpoint with their solves batched (:func:`play_episodes`);
    Random's, which plan nothing, one after another."""
    if cfg.policy == "random" or len(seeds) == 1:
        return [run_episode(ckpt, scene, cfg, s, g, n, trust, backbone) for s, g, n in zip(starts, goals, seeds)]
    envs, policy = _setup(ckpt, scene, cfg, trust, backbone, copies=len(seeds))
    return play_episodes(envs, policy, cfg, starts, goals, seeds)


def evaluate(data, cfg: EvalConfig, ckpt=None, out=None, workers: int = 1, progress: bool = True,
             trust: bool = False, backbone=None, threads: int | None = None, batch: int = 1) -> dict:
    """Run the protocol; write ``results.json``, ``results.csv`` and ``success.png`` into ``out``.

    ``trust`` and ``backbone`` go to :func:`~torchrl_pcjepa.models.load_world_model` (and ``trust``
    to the target head's loading). With ``workers > 1`` each worker process runs torch on
    ``threads`` threads (None: the usable cores shared among the workers, at least one each), so
    the workers do not run more threads than there are cores (benchmarks/eval.py). ``batch``
    episodes run in lockstep with their CEM solves in one planner call (:func:`play_episodes`;
    our planner only); the journal then advances a batch at a time."""
    if batch < 1:
        raise ValueError(f"batch is a number of episodes planned together, at least 1, got {batch}")
    if batch > 1 and cfg.policy == "mpc" and cfg.planner != "ours":
        raise ValueError(f"--batch {batch}: the {cfg.planner} planner draws from torch's global generator, "
                         "so batched episodes would plan otherwise than alone; use --batch 1")
    ds = open_dataset(data)
    if cfg.policy == "mpc" and ckpt is None:
        raise ValueError("--policy mpc needs --ckpt")
    if cfg.budget % 5:
        raise ValueError(f"the budget of {cfg.budget} env steps is not a whole number of 5-step blocks")
    from torchrl_pcjepa.planning import CEMConfig

    if 5 * CEMConfig().horizon > cfg.budget:
        raise ValueError(f"the planning horizon of {5 * CEMConfig().horizon} env steps is longer than "
                         f"the budget of {cfg.budget}")
    if cfg.policy == "mpc":
        from torchrl_pcjepa.models import load_world_model

        wm = load_world_model(ckpt, backbone=backbone, trust=trust)
        if wm.card["scene"] != ds.scene:
            raise ValueError(f"checkpoint was trained on scene {wm.card['scene']!r}, the dataset is {ds.scene!r}")
        if cfg.goal_ckpt is not None:
            from torchrl_pcjepa.models.target import load_target_head

            load_target_head(cfg.goal_ckpt, wm, trust=trust)  # refuses another model's head before any episode
    if cfg.episodes > 1000:
        raise ValueError(f"{cfg.episodes} episodes per seed: at most 1000 (episode seeds are 1000·seed + index)")
    tasks = []
    for seed in cfg.seeds:
        for e, (s, g) in enumerate(start_goal_pairs(ds, seed, cfg.episodes, cfg.goal_offset)):
            tasks.append((seed, ds.frames["state"][s].numpy(), ds.frames["state"][g].numpy(), 1000 * seed + e))
    identity = run_identity(ds, tasks, ckpt, cfg.goal_ckpt)
    journal = None if out is None else _Journal(Path(out), json.loads(json.dumps({
        "scene": ds.scene, "data": recorded_path(data),
        "checkpoint": None if ckpt is None else recorded_path(ckpt), "config": asdict(cfg),
        "identity": identity, "versions": package_versions()})), identity_aliases(ds, ckpt, cfg.goal_ckpt))
    done = {} if journal is None else journal.done
    todo = [t for t in tasks if t[3] not in done]
    bar = progress_bar(total=len(tasks), initial=len(tasks) - len(todo),
               desc=f"evaluating {cfg.policy if cfg.policy == 'random' else cfg.planner}",
               disable=not progress)
    ckpt = None if ckpt is None else str(ckpt)
    chunks = [todo[i:i + batch] for i in range(0, len(todo), batch)]
    n = len(chunks)
    args = [[ckpt] * n, [ds.scene] * n, [cfg] * n, [[t[1] for t in c] for c in chunks],
            [[t[2] for t in c] for c in chunks], [[t[3] for t in c] for c in chunks], [trust] * n, [backbone] * n]
    if workers > 1 and todo:
        pool = process_pool(workers, threads or max(1, usable_cores() // workers))
        outcomes = pool.map(run_episodes, *args)
    else:
        pool, outcomes = None, map(run_episodes, *args)
    for chunk, results in zip(chunks, outcomes):
        for (*_, number), (ok, ts) in zip(chunk, results):
            done[number] = (bool(ok), ts)
            if journal is not None:
                journal.append(number, bool(ok), ts)
            bar.update(1)
        bar.set_postfix(success=f"{np.mean([x[0] for x in done.values()]):.2f}")
    if pool is not None:
        pool.shutdown()
    bar.close()
    results = {seed: [done[t[3]][0] for t in tasks if t[0] == seed] for seed in cfg.seeds}
    times = [x for t in tasks for x in done[t[3]][1]]
    rates = [100 * float(np.mean(results[s])) for s in cfg.seeds]
    from envs import make_scene

    scene = make_scene(ds.scene)
    solved = 100 * float(np.mean([scene.success(t[1], t[2]) for t in tasks]))
    summary = {"scene": ds.scene, "checkpoint": None if ckpt is None else recorded_path(ckpt),
               "data": recorded_path(data), "identity": identity,
               "tasks_sha256_per_seed": seed_task_hashes(tasks), "versions": package_versions(),
               "config": asdict(cfg), "seeds": list(cfg.seeds),
               "solved_at_start_percent": solved, "per_seed": rates,
               "mean": float(np.mean(rates)), "sd": float(np.std(rates, ddof=1)) if len(rates) > 1 else 0.0,
               "episodes": len(tasks), "solve_seconds_mean": float(np.mean(times)) if times else None}
    if out is not None:
        _write(Path(out), summary)
    return summary


class _Journal:
    """``episodes.jsonl``: the run's identity on the first line, then one line per finished episode,
    flushed to disk as it comes; a line cut short by a kill is dropped on resume.

    A journal resumes only a run with the same content identity and configuration; the paths it
    records are for people (a dataset or checkpoint moved elsewhere still resumes). ``aliases`` are
    the hashes an older journal may hold for the same dataset and cards (:func:`identity_aliases`)."""

    def __init__(self, out: Path, header: dict, aliases: dict[str, set[str]] | None = None) -> None:
        out.mkdir(parents=True, exist_ok=True)
        self.path, self.done = out / "episodes.jsonl", {}
        if self.path.exists():
            raw = self.path.read_bytes()
            whole = raw.rfind(b"\n") + 1  # a kill mid-write leaves a partial last line
            lines = raw[:whole].decode().splitlines()
            if lines:
                theirs = _journal_line(self.path, lines[0], 1)
                diff = _differences(theirs, header, aliases)
                if diff:
                    raise ValueError(f"{out} holds an evaluation of another run (different "
                                     f"{', '.join(diff)}); use another --out or delete {self.path}")
                for n, line in enumerate(lines[1:], 2):
                    e = _journal_line(self.path, line, n)
                    if not (isinstance(e.get("episode"), int) and isinstance(e.get("success"), bool)
                            and isinstance(e.get("solve_seconds"), list)):
                        raise ValueError(f"{self.path}: line {n} is not a journaled episode; delete the "
                                         "file to evaluate again")
                    self.done[e["episode"]] = (e["success"], e["solve_seconds"])
                with open(self.path, "r+b") as f:
                    f.truncate(whole)
                return
        self._write_line(header, mode="w")

    def append(self, number: int, success: bool, solve_seconds: list[float]) -> None:
        self._write_line({"episode": number, "success": success, "solve_seconds": solve_seconds})

    def _write_line(self, record: dict, mode: str = "a") -> None:
        line = json.dumps(record) + "\n"
        try:
            with open(self.path, mode) as f:
                f.write(line)
                f.flush()
                os.fsync(f.fileno())
        except OSError as err:
            # A line cut short is dropped on resume; the finished episodes before it stay.
            raise WriteError(err.errno, f"cannot write {self.path}: {os.strerror(err.errno) if err.errno else err}") from None


def _journal_line(path: Path, line: str, number: int) -> dict:
    try:
        record = json.loads(line)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: line {number} is not JSON ({err}); delete the file to evaluate again") from None
    if not isinstance(record, dict):
        raise ValueError(f"{path}: line {number} is not a journal record; delete the file to evaluate again")
    return record


def _differences(theirs: dict, ours: dict, aliases: dict[str, set[str]] | None = None) -> list[str]:
    """What makes two journal headers different runs: the scene, the configuration and every
    content hash (a journal without hashes predates them and cannot prove it is the same run).
    ``aliases`` holds other hashes of ours, by key, that name the same content."""
    diff = ["scene"] * (theirs.get("scene") != ours.get("scene"))
    diff += ["config"] * (_with_defaults(theirs.get("config") or {}) != _with_defaults(ours["config"]))
    mine, other = ours["identity"], theirs.get("identity") or {}
    names = {"weights_sha256": "model weights", "card_sha256": "model card",
             "goal_weights_sha256": "target-head weights", "goal_card_sha256": "target-head card",
             "dataset_meta_sha256": "dataset", "tasks_sha256": "start-goal tasks"}
    aliases = aliases or {}
    return diff + [names[k] for k in mine if other.get(k) != mine[k] and other.get(k) not in aliases.get(k, ())]


def _with_defaults(config: dict) -> dict:
    """A journal's configuration with the defaults of settings added since it was written."""
    defaults = json.loads(json.dumps(asdict(EvalConfig())))
    return {**{k: v for k, v in defaults.items() if k not in config}, **config}


def _write(out: Path, summary: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "results.json", lambda tmp: tmp.write_text(json.dumps(summary, indent=1)))

    def write_csv(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["seed", "success_percent"])
            w.writerows(zip(summary["seeds"], summary["per_seed"]))

    atomic_write(out / "results.csv", write_csv)
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.bar(range(len(summary["per_seed"])), summary["per_seed"], color="steelblue")
    ax.set_xticks(range(len(summary["seeds"])), [str(x) for x in summary["seeds"]])
    ax.axhline(summary["mean"], color="k", ls="--", label=f"mean {summary['mean']:.1f} ± {summary['sd']:.1f}")
    ax.set_xlabel("seed")
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    c = summary["config"]
    goal = ", goal from a 3-D target" if c.get("goal") == "target" else ""
    ax.set_title(f"{summary['scene']}: {c['policy'] if c['policy'] == 'random' else c['planner']}{goal}, "
                 f"{c['episodes']} episodes per seed", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        atomic_write(out / "success.png", lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)
